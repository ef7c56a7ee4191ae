"""Reading `uavnav report`'s comparisons.csv from the benchmark scripts: a row compares runs A
and B as A - B, in whichever order the report put them; `oriented` turns it into the order the
script asks for."""


def oriented(row, first, second):
    """The row's rates, difference and 95 % interval as `first - second` (fractions), or None
    when the row does not compare those two runs."""
    if (row["a"], row["b"]) == (first, second):
        sign = 1.0
    elif (row["a"], row["b"]) == (second, first):
        sign = -1.0
    else:
        return None
    rate_a, rate_b = float(row["rate_a"]), float(row["rate_b"])
    interval = None
    if row["ci_lo"]:
        interval = tuple(sorted((sign * float(row["ci_lo"]), sign * float(row["ci_hi"]))))
    return {
        "first": rate_a if sign > 0 else rate_b,
        "second": rate_b if sign > 0 else rate_a,
        "difference": sign * float(row["difference"]),
        "interval": interval,
    }
