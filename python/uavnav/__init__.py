"""uavnav for Python: the closed-loop simulator of ``uavnav bench`` as Gymnasium environments
(:func:`make_env`, :func:`make_vec_env`), a base class for ``process:`` submissions
(:class:`Policy`), and a dataset folder as Hugging Face ``datasets`` (:func:`load_dataset`).

Submodules load on first use: ``from uavnav import Policy`` needs only numpy and Pillow and
does not load the simulator, so a submission starts fast inside the benchmark's sandbox.
"""

__version__ = "0.1.0"

__all__ = ["FlightEnv", "FlightVectorEnv", "Policy", "load_dataset", "make_env", "make_vec_env"]

_WHERE = {
    "FlightEnv": "env",
    "FlightVectorEnv": "env",
    "make_env": "env",
    "make_vec_env": "env",
    "Policy": "policy",
    "load_dataset": "data",
}


def __getattr__(name):
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'uavnav' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(list(globals()) + __all__)
