//! AdamW whose state can be saved and restored, so that a training stopped between two batches
//! continues exactly where it was. `candle_nn::AdamW` keeps its moments private; this one takes
//! the same steps (the same tensor operations in the same order, so the same bits: the tests
//! compare the two) and exposes the moments and the step count.

use std::collections::HashMap;

use candle_core::{backprop::GradStore, Result, Tensor, Var};
use candle_nn::{Optimizer, ParamsAdamW};

/// One optimised variable with its first and second moments.
struct Slot {
    var: Var,
    m: Var,
    v: Var,
}

/// AdamW with decoupled weight decay, as in `candle_nn::AdamW`.
pub struct AdamW {
    slots: Vec<Slot>,
    step_t: usize,
    params: ParamsAdamW,
}

impl AdamW {
    /// Steps taken so far (the bias corrections depend on it).
    pub fn steps(&self) -> usize {
        self.step_t
    }

    /// The moments as tensors named `m.{i}` and `v.{i}`, `i` the variable's position in the
    /// list the optimiser was built from.
    ///
    /// # Errors
    /// Candle errors.
    pub fn state(&self) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for (i, slot) in self.slots.iter().enumerate() {
            out.insert(format!("m.{i}"), slot.m.as_tensor().copy()?);
            out.insert(format!("v.{i}"), slot.v.as_tensor().copy()?);
        }
        Ok(out)
    }

    /// Restores the moments of [`AdamW::state`] and the step count.
    ///
    /// # Errors
    /// A missing moment or one of another shape than its variable.
    pub fn restore(&mut self, state: &HashMap<String, Tensor>, steps: usize) -> Result<()> {
        for (i, slot) in self.slots.iter().enumerate() {
            for (name, moment) in [(format!("m.{i}"), &slot.m), (format!("v.{i}"), &slot.v)] {
                let tensor =
                    state.get(&name).ok_or_else(|| candle_core::Error::Msg(format!("no optimiser moment {name}")))?;
                if tensor.dims() != moment.dims() {
                    return Err(candle_core::Error::Msg(format!(
                        "optimiser moment {name} has shape {:?}, its variable {:?}",
                        tensor.dims(),
                        moment.dims()
                    )));
                }
                moment.set(&tensor.to_dtype(moment.dtype())?)?;
            }
        }
        self.step_t = steps;
        Ok(())
    }
}

impl Optimizer for AdamW {
    type Config = ParamsAdamW;

    fn new(vars: Vec<Var>, params: ParamsAdamW) -> Result<Self> {
        let slots = vars
            .into_iter()
            .filter(|var| var.dtype().is_float())
            .map(|var| {
                let m = Var::zeros(var.shape(), var.dtype(), var.device())?;
                let v = Var::zeros(var.shape(), var.dtype(), var.device())?;
                Ok(Slot { var, m, v })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { slots, step_t: 0, params })
    }

    fn learning_rate(&self) -> f64 {
        self.params.lr
    }

    fn set_learning_rate(&mut self, lr: f64) {
        self.params.lr = lr;
    }

    fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step_t += 1;
        let ParamsAdamW { lr, beta1, beta2, eps, weight_decay } = self.params;
        let correct_m = 1f64 / (1f64 - beta1.powi(self.step_t as i32));
        let correct_v = 1f64 / (1f64 - beta2.powi(self.step_t as i32));
        for slot in &self.slots {
            let Some(g) = grads.get(&slot.var) else { continue };
            let m = ((slot.m.as_tensor() * beta1)? + (g * (1.0 - beta1))?)?;
            let v = ((slot.v.as_tensor() * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
            let step = ((&m * correct_m)? / ((&v * correct_v)?.sqrt()? + eps)?)?;
            let decayed = (slot.var.as_tensor() * (1f64 - lr * weight_decay))?;
            let next = (decayed - (step * lr)?)?;
            slot.m.set(&m)?;
            slot.v.set(&v)?;
            slot.var.set(&next)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{DType, Device, Tensor};

    use super::*;

    fn vars(seed: u32) -> Vec<Var> {
        let values = |n: usize, k: u32| -> Vec<f32> {
            (0..n)
                .map(|i| (((i as u32).wrapping_mul(2_654_435_761) ^ (seed + k)) % 1000) as f32 / 500.0 - 1.0)
                .collect()
        };
        vec![
            Var::from_tensor(&Tensor::from_vec(values(12, 1), (3, 4), &Device::Cpu).unwrap()).unwrap(),
            Var::from_tensor(&Tensor::from_vec(values(5, 2), 5, &Device::Cpu).unwrap()).unwrap(),
        ]
    }

    /// A loss whose gradients differ from step to step.
    fn loss(vars: &[Var], step: usize) -> Tensor {
        let a = (vars[0].as_tensor().sqr().unwrap().sum_all().unwrap() * (1.0 + step as f64)).unwrap();
        let b = (vars[1].as_tensor().sin().unwrap().sum_all().unwrap() * 0.5).unwrap();
        (a + b).unwrap()
    }

    fn bits(vars: &[Var]) -> Vec<u32> {
        vars.iter()
            .flat_map(|v| v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap())
            .map(f32::to_bits)
            .collect()
    }

    const PARAMS: ParamsAdamW = ParamsAdamW { lr: 0.05, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.1 };

    #[test]
    fn steps_like_candles_adamw_bit_for_bit() {
        let (ours, theirs) = (vars(7), vars(7));
        let mut a = AdamW::new(ours.clone(), PARAMS).unwrap();
        let mut b = candle_nn::AdamW::new(theirs.clone(), PARAMS).unwrap();
        for step in 0..6 {
            a.set_learning_rate(0.05 / (1.0 + step as f64));
            b.set_learning_rate(0.05 / (1.0 + step as f64));
            a.backward_step(&loss(&ours, step)).unwrap();
            b.backward_step(&loss(&theirs, step)).unwrap();
        }
        assert_eq!(bits(&ours), bits(&theirs));
        assert_ne!(bits(&ours), bits(&vars(7)), "the steps moved the variables");
    }

    #[test]
    fn a_restored_optimiser_continues_as_if_never_stopped() {
        let straight = vars(3);
        let mut a = AdamW::new(straight.clone(), PARAMS).unwrap();
        for step in 0..5 {
            a.backward_step(&loss(&straight, step)).unwrap();
        }
        let resumed = vars(3);
        let mut b = AdamW::new(resumed.clone(), PARAMS).unwrap();
        for step in 0..2 {
            b.backward_step(&loss(&resumed, step)).unwrap();
        }
        // Stop after two steps: only the variables, the moments and the count survive.
        let (state, steps) = (b.state().unwrap(), b.steps());
        let saved: Vec<Tensor> = resumed.iter().map(|v| v.as_tensor().copy().unwrap()).collect();
        let again = vars(99);
        for (var, tensor) in again.iter().zip(&saved) {
            var.set(tensor).unwrap();
        }
        let mut c = AdamW::new(again.clone(), PARAMS).unwrap();
        c.restore(&state, steps).unwrap();
        for step in 2..5 {
            c.backward_step(&loss(&again, step)).unwrap();
        }
        assert_eq!(bits(&again), bits(&straight));

        // Without the moments the continuation differs: the state is what makes it exact.
        let fresh = vars(5);
        for (var, tensor) in fresh.iter().zip(&saved) {
            var.set(tensor).unwrap();
        }
        let mut d = AdamW::new(fresh.clone(), PARAMS).unwrap();
        for step in 2..5 {
            d.backward_step(&loss(&fresh, step)).unwrap();
        }
        assert_ne!(bits(&fresh), bits(&straight));
    }

    #[test]
    fn a_moment_of_another_shape_is_refused() {
        let mut a = AdamW::new(vars(1), PARAMS).unwrap();
        let mut state = a.state().unwrap();
        state.insert("v.1".into(), Tensor::zeros(4, DType::F32, &Device::Cpu).unwrap());
        let err = a.restore(&state, 3).err().unwrap().to_string();
        assert!(err.contains("v.1") && err.contains("[4]"), "{err}");
        state.remove("v.1");
        assert!(a.restore(&state, 3).err().unwrap().to_string().contains("no optimiser moment v.1"));
    }
}
