//! Adam on candle's variables, for the encoder's pre-training: the engine's update rule
//! ([`crate::engine::adam`]) fused and in place, two passes over each parameter (moments,
//! then the step) instead of the dozen tensor operations candle's optimiser runs per
//! variable.

use crate::engine::adam::{AdamConfig, Rates};
use crate::nets::Params;
use crate::storage::{f32_values, f32_values_mut};
use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, InplaceOp2, Layout, Result, Tensor, Var, bail};

/// Updates the packed moments [m; v] from a gradient.
struct Moments(Rates);

impl InplaceOp2 for Moments {
    fn name(&self) -> &'static str {
        "adam-moments"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        let g = f32_values(s2, l2, "adam: gradient")?;
        let mv = f32_values_mut(s1, l1, "adam: moments")?;
        let n = g.len();
        if mv.len() != 2 * n {
            bail!("adam: {} moments for {n} parameters", mv.len());
        }
        let (m, v) = mv.split_at_mut(n);
        for ((m, v), g) in m.iter_mut().zip(v.iter_mut()).zip(g) {
            self.0.moments(m, v, *g);
        }
        Ok(())
    }
}

/// Moves a parameter by the bias-corrected moments.
struct Step(Rates);

impl InplaceOp2 for Step {
    fn name(&self) -> &'static str {
        "adam-step"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        let mv = f32_values(s2, l2, "adam: moments")?;
        let p = f32_values_mut(s1, l1, "adam: parameters")?;
        let (m, v) = mv.split_at(p.len());
        for ((p, m), v) in p.iter_mut().zip(m).zip(v) {
            *p -= self.0.delta(*m, *v);
        }
        Ok(())
    }
}

/// Adam over one network's parameters.
#[derive(Debug)]
pub struct Adam {
    pub config: AdamConfig,
    params: Vec<(String, Var)>,
    /// Per parameter, [m; v] flattened.
    moments: Vec<Tensor>,
    /// Steps taken.
    pub t: u64,
}

impl Adam {
    pub fn new(params: &Params, config: AdamConfig) -> Result<Adam> {
        let moments = params
            .0
            .iter()
            .map(|(_, v)| Tensor::zeros(2 * v.elem_count(), v.dtype(), v.device()))
            .collect::<Result<_>>()?;
        Ok(Adam {
            config,
            params: params.0.clone(),
            moments,
            t: 0,
        })
    }

    /// One step with the gradients in `grads`; parameters without a gradient stay put.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.t += 1;
        let rates = Rates::new(&self.config, self.t);
        let (moments, step) = (Moments(rates), Step(rates));
        for ((_, var), mv) in self.params.iter().zip(&self.moments) {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let g = g.flatten_all()?.contiguous()?;
            mv.inplace_op2(&g, &moments)?;
            var.as_tensor().inplace_op2(mv, &step)?;
        }
        Ok(())
    }

    /// Named optimiser state, for checkpoints.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        self.params
            .iter()
            .zip(&self.moments)
            .map(|((name, _), mv)| (format!("adam.{name}"), mv.clone()))
            .collect()
    }

    /// Restores the moments from a checkpoint's tensors.
    pub fn restore(&mut self, get: &dyn Fn(&str) -> Result<Tensor>, t: u64) -> Result<()> {
        for ((name, _), mv) in self.params.iter().zip(&mut self.moments) {
            let saved = get(&format!("adam.{name}"))?;
            if saved.dims() != mv.dims() {
                bail!(
                    "checkpoint: adam.{name} has shape {:?}, expected {:?}",
                    saved.dims(),
                    mv.dims()
                );
            }
            *mv = saved.copy()?;
        }
        self.t = t;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The fused step against Adam written out by hand.
    #[test]
    fn matches_the_textbook_update() {
        let dev = Device::Cpu;
        let var = Var::from_tensor(&Tensor::new(&[1.0f32, -2.0, 0.5], &dev).unwrap()).unwrap();
        let params = Params(vec![("x".into(), var.clone())]);
        let mut adam = Adam::new(&params, AdamConfig::default()).unwrap();
        let mut x = [1.0f64, -2.0, 0.5];
        let (mut m, mut v) = ([0.0f64; 3], [0.0f64; 3]);
        for t in 1..=5 {
            // f(x) = sum(x^2 * w): gradient 2 x w.
            let w = Tensor::new(&[1.0f32, 3.0, -0.5], &dev).unwrap();
            let loss = (var.as_tensor().sqr().unwrap() * &w)
                .unwrap()
                .sum_all()
                .unwrap();
            let grads = loss.backward().unwrap();
            adam.step(&grads).unwrap();
            let c = AdamConfig::default();
            for k in 0..3 {
                let g = 2.0 * x[k] * [1.0, 3.0, -0.5][k];
                m[k] = c.beta1 * m[k] + (1.0 - c.beta1) * g;
                v[k] = c.beta2 * v[k] + (1.0 - c.beta2) * g * g;
                let mh = m[k] / (1.0 - c.beta1.powi(t));
                let vh = v[k] / (1.0 - c.beta2.powi(t));
                x[k] -= c.lr * mh / (vh.sqrt() + c.eps);
            }
        }
        let got: Vec<f32> = var.as_tensor().to_vec1().unwrap();
        for k in 0..3 {
            assert!((got[k] as f64 - x[k]).abs() < 1e-6, "{got:?} vs {x:?}");
        }
    }
}
