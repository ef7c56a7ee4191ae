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

/// The same AdamW on variables packed end to end in one buffer, updated in one parallel pass
/// over memory. Each element takes the operations of [`AdamW::step`] in its order and at its
/// precision (candle's scalar ops are `x * a + b` in f32), so both give the same bits.
pub struct FlatAdamW {
    /// Length of each variable, in packing order: the `i` of the moments `m.{i}` and `v.{i}`.
    lengths: Vec<usize>,
    m: Vec<f32>,
    v: Vec<f32>,
    step_t: usize,
    params: ParamsAdamW,
}

impl FlatAdamW {
    /// An optimiser for variables of `lengths` values, packed in that order.
    pub fn new(lengths: Vec<usize>, params: ParamsAdamW) -> FlatAdamW {
        let total = lengths.iter().sum();
        FlatAdamW { lengths, m: vec![0.0; total], v: vec![0.0; total], step_t: 0, params }
    }

    pub fn steps(&self) -> usize {
        self.step_t
    }

    pub fn set_learning_rate(&mut self, lr: f64) {
        self.params.lr = lr;
    }

    /// One step of `values` by `grads` (both packed as the lengths say).
    ///
    /// # Panics
    /// Buffers of another length than the variables': a caller's bug.
    pub fn step(&mut self, values: &mut [f32], grads: &[f32]) {
        assert!(values.len() == self.m.len() && grads.len() == self.m.len(), "FlatAdamW: buffers of another size");
        use rayon::prelude::*;
        self.step_t += 1;
        let ParamsAdamW { lr, beta1, beta2, eps, weight_decay } = self.params;
        let correct_m = (1f64 / (1f64 - beta1.powi(self.step_t as i32))) as f32;
        let correct_v = (1f64 / (1f64 - beta2.powi(self.step_t as i32))) as f32;
        let (b1, rest1, b2, rest2) = (beta1 as f32, (1.0 - beta1) as f32, beta2 as f32, (1.0 - beta2) as f32);
        let (eps, decay, lr) = (eps as f32, (1f64 - lr * weight_decay) as f32, lr as f32);
        const BLOCK: usize = 1 << 14;
        values
            .par_chunks_mut(BLOCK)
            .zip(grads.par_chunks(BLOCK))
            .zip(self.m.par_chunks_mut(BLOCK))
            .zip(self.v.par_chunks_mut(BLOCK))
            .for_each(|(((x, g), m), v)| {
                for (((x, &g), m), v) in x.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
                    *m = (*m * b1 + 0.0) + (g * rest1 + 0.0);
                    *v = (*v * b2 + 0.0) + ((g * g) * rest2 + 0.0);
                    let step = (*m * correct_m + 0.0) / ((*v * correct_v + 0.0).sqrt() * 1.0 + eps);
                    *x = (*x * decay + 0.0) - (step * lr + 0.0);
                }
            });
    }

    /// The moments as tensors named as [`AdamW::state`] names them.
    ///
    /// # Errors
    /// Candle errors.
    pub fn state(&self) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        let mut start = 0;
        for (i, &n) in self.lengths.iter().enumerate() {
            let cpu = &candle_core::Device::Cpu;
            out.insert(format!("m.{i}"), Tensor::from_slice(&self.m[start..start + n], n, cpu)?);
            out.insert(format!("v.{i}"), Tensor::from_slice(&self.v[start..start + n], n, cpu)?);
            start += n;
        }
        Ok(out)
    }

    /// Restores moments saved by either optimiser, and the step count.
    ///
    /// # Errors
    /// A missing moment or one of another size than its variable.
    pub fn restore(&mut self, state: &HashMap<String, Tensor>, steps: usize) -> Result<()> {
        let mut start = 0;
        for (i, &n) in self.lengths.iter().enumerate() {
            for (name, moment) in [(format!("m.{i}"), &mut self.m), (format!("v.{i}"), &mut self.v)] {
                let tensor =
                    state.get(&name).ok_or_else(|| candle_core::Error::Msg(format!("no optimiser moment {name}")))?;
                if tensor.elem_count() != n {
                    return Err(candle_core::Error::Msg(format!(
                        "optimiser moment {name} has shape {:?}, its variable {n} values",
                        tensor.dims()
                    )));
                }
                let values = tensor.flatten_all()?.to_dtype(candle_core::DType::F32)?.to_vec1::<f32>()?;
                moment[start..start + n].copy_from_slice(&values);
            }
            start += n;
        }
        self.step_t = steps;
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

    #[test]
    fn the_packed_optimiser_steps_like_the_tensor_one_bit_for_bit() {
        let ours = vars(11);
        let mut a = AdamW::new(ours.clone(), PARAMS).unwrap();
        let lengths: Vec<usize> = ours.iter().map(|v| v.elem_count()).collect();
        let mut flat = FlatAdamW::new(lengths, PARAMS);
        let mut values: Vec<f32> =
            ours.iter().flat_map(|v| v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap()).collect();
        for step in 0..6 {
            let lr = 0.05 / (1.0 + step as f64);
            a.set_learning_rate(lr);
            flat.set_learning_rate(lr);
            // The gradients at the flat copy's values, taken through candle on a scratch copy.
            let scratch = vars(11);
            let mut start = 0;
            for v in &scratch {
                let n = v.elem_count();
                v.set(&Tensor::from_slice(&values[start..start + n], v.shape(), &Device::Cpu).unwrap()).unwrap();
                start += n;
            }
            let grads = loss(&scratch, step).backward().unwrap();
            let g: Vec<f32> = scratch
                .iter()
                .flat_map(|v| grads.get(v).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap())
                .collect();
            flat.step(&mut values, &g);
            a.backward_step(&loss(&ours, step)).unwrap();
        }
        let want: Vec<u32> = bits(&ours);
        assert_eq!(values.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), want);
        // The moments cross over: the tensor optimiser's state restores the flat one.
        let mut again = FlatAdamW::new(ours.iter().map(|v| v.elem_count()).collect(), PARAMS);
        again.restore(&a.state().unwrap(), a.steps()).unwrap();
        let (s1, s2) = (again.state().unwrap(), flat.state().unwrap());
        for (name, t) in &s1 {
            assert_eq!(t.to_vec1::<f32>().unwrap(), s2[name].to_vec1::<f32>().unwrap(), "{name}");
        }
    }
}
