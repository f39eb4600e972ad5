//! AMSGrad ("On the Convergence of Adam and Beyond"), docs/protocols.md §5, as a
//! `candle_nn::Optimizer` whose whole state (m, v, v̂_max, step t) can be saved to and restored
//! from safetensors.
//! Implements eq. (12) of docs/protocols.md.
//!
//! The update is PyTorch's `Adam(amsgrad=True)` with bias correction:
//! `m ← β1·m + (1−β1)·g`, `v ← β2·v + (1−β2)·g²`, `v̂ ← max(v̂, v)`,
//! `p ← p − lr/(1−β1^t) · m / (sqrt(v̂)/sqrt(1−β2^t) + eps)`.
//! The in-place kernels of that update are `vo_kernels::amsgrad`.

use std::collections::HashMap;
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{Optimizer, VarMap};
use serde::{Deserialize, Serialize};
use vo_kernels::amsgrad::{amsgrad_update, amsgrad_update_reference, AmsGradCoeffs};

/// Hyper-parameters of AMSGrad.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AmsGradConfig {
    /// Learning rate.
    pub lr: f64,
    /// First-moment decay β1.
    pub beta1: f64,
    /// Second-moment decay β2.
    pub beta2: f64,
    /// Denominator stabiliser.
    pub eps: f64,
}

impl Default for AmsGradConfig {
    fn default() -> Self {
        AmsGradConfig {
            lr: 2e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// Errors when saving or restoring the optimiser state.
#[derive(Debug, thiserror::Error)]
pub enum AmsGradError {
    /// A tensor op or safetensors I/O failed.
    #[error("optimizer state {path}: {source}")]
    Io {
        /// The state file.
        path: String,
        /// The underlying error.
        source: candle_core::Error,
    },
    /// The file does not hold the state of these variables.
    #[error("optimizer state {path}: {msg}")]
    Mismatch {
        /// The state file.
        path: String,
        /// What does not match.
        msg: String,
    },
}

/// One optimised variable and its moments, packed as `state = [m | v | v̂_max]` (3·n elements)
/// so that one in-place pass updates all three.
#[derive(Debug)]
struct Slot {
    name: String,
    var: Var,
    state: Tensor,
}

impl Slot {
    fn len(&self) -> usize {
        self.var.elem_count()
    }

    /// Moment `k` (0 = m, 1 = v, 2 = v̂_max) in the variable's shape.
    fn moment(&self, k: usize) -> candle_core::Result<Tensor> {
        self.state
            .narrow(0, k * self.len(), self.len())?
            .reshape(self.var.shape())
    }
}

/// The AMSGrad optimiser.
#[derive(Debug)]
pub struct AmsGrad {
    slots: Vec<Slot>,
    config: AmsGradConfig,
    step: u64,
}

/// Key of the step counter in the state file.
const STEP_KEY: &str = "amsgrad.step";

impl AmsGrad {
    /// An optimiser over named variables (the names key the saved state).
    pub fn new_named(vars: Vec<(String, Var)>, config: AmsGradConfig) -> candle_core::Result<Self> {
        let mut slots = Vec::with_capacity(vars.len());
        for (name, var) in vars {
            if !var.dtype().is_float() {
                continue;
            }
            let state = Tensor::zeros(3 * var.elem_count(), var.dtype(), var.device())?;
            slots.push(Slot { name, var, state });
        }
        Ok(AmsGrad {
            slots,
            config,
            step: 0,
        })
    }

    /// An optimiser over every variable of a `VarMap`, in name order (deterministic).
    pub fn from_varmap(varmap: &VarMap, config: AmsGradConfig) -> candle_core::Result<Self> {
        Self::new_named(sorted_vars(varmap), config)
    }

    /// Number of updates applied so far (t).
    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// The hyper-parameters.
    pub fn config(&self) -> AmsGradConfig {
        self.config
    }

    /// The state as named tensors: `m.NAME`, `v.NAME`, `vmax.NAME` and the step counter.
    pub fn state_tensors(&self) -> candle_core::Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for s in &self.slots {
            // Copies: the file holds each moment on its own, and later steps update `state`
            // in place.
            out.insert(format!("m.{}", s.name), s.moment(0)?.copy()?);
            out.insert(format!("v.{}", s.name), s.moment(1)?.copy()?);
            out.insert(format!("vmax.{}", s.name), s.moment(2)?.copy()?);
        }
        // f64 holds every step count a run can reach exactly (< 2^53).
        let step = Tensor::new(&[self.step as f64], &Device::Cpu)?;
        out.insert(STEP_KEY.to_string(), step);
        Ok(out)
    }

    /// Writes the state to a safetensors file.
    pub fn save(&self, path: &Path) -> Result<(), AmsGradError> {
        let io = |source| AmsGradError::Io {
            path: path.display().to_string(),
            source,
        };
        let tensors = self.state_tensors().map_err(io)?;
        candle_core::safetensors::save(&tensors, path).map_err(io)
    }

    /// Restores the state from a safetensors file written by [`AmsGrad::save`] for the same
    /// variables; on error the optimiser is unchanged.
    pub fn load(&mut self, path: &Path) -> Result<(), AmsGradError> {
        let p = path.display().to_string();
        let dev = self
            .slots
            .first()
            .map(|s| s.var.device().clone())
            .unwrap_or(Device::Cpu);
        let tensors =
            candle_core::safetensors::load(path, &dev).map_err(|source| AmsGradError::Io {
                path: p.clone(),
                source,
            })?;
        self.load_tensors(&tensors)
            .map_err(|msg| AmsGradError::Mismatch { path: p, msg })
    }

    /// One update; `fused` = false forces the tensor-op form (the in-place kernels' oracle).
    fn update(&mut self, grads: &GradStore, fused: bool) -> candle_core::Result<()> {
        self.step += 1;
        let c = self.config;
        let coeffs = AmsGradCoeffs::at_step(c.lr, c.beta1, c.beta2, c.eps, self.step);
        for s in self.slots.iter_mut() {
            let Some(g) = grads.get(&s.var) else { continue };
            let g = g.detach();
            // The in-place kernels run on the CPU and, with `cuda`, on CUDA f32 (issue 23).
            let on_kernels =
                s.var.device().is_cpu() || vo_kernels::cuda::runs_fused(s.var.as_tensor());
            if fused && on_kernels && g.dims() == s.var.dims() {
                amsgrad_update(s.var.as_tensor(), &s.state, &g, coeffs)?;
            } else {
                let (param, state) =
                    amsgrad_update_reference(s.var.as_tensor(), &s.state, &g, coeffs)?;
                s.var.set(&param)?;
                s.state = state;
            }
        }
        Ok(())
    }

    fn load_tensors(&mut self, tensors: &HashMap<String, Tensor>) -> Result<(), String> {
        let step = tensors
            .get(STEP_KEY)
            .ok_or_else(|| format!("no `{STEP_KEY}` entry"))?
            .to_dtype(DType::F64)
            .and_then(|t| t.flatten_all()?.to_vec1::<f64>())
            .map_err(|e| e.to_string())?;
        let step = match step.as_slice() {
            [s] if *s >= 0.0 && s.fract() == 0.0 => *s as u64,
            _ => return Err(format!("`{STEP_KEY}` is not a step count: {step:?}")),
        };
        let expected = 3 * self.slots.len() + 1;
        if tensors.len() != expected {
            return Err(format!(
                "{} entries, expected {expected} for {} variables",
                tensors.len(),
                self.slots.len()
            ));
        }
        let mut new_state = Vec::with_capacity(self.slots.len());
        for s in &self.slots {
            let get = |prefix: &str| -> Result<Tensor, String> {
                let key = format!("{prefix}.{}", s.name);
                let t = tensors
                    .get(&key)
                    .ok_or_else(|| format!("missing `{key}`"))?;
                if t.dims() != s.var.dims() {
                    return Err(format!(
                        "`{key}` has shape {:?}, the variable has {:?}",
                        t.dims(),
                        s.var.dims()
                    ));
                }
                t.to_dtype(s.var.dtype())
                    .and_then(|t| t.to_device(s.var.device()))
                    .and_then(|t| t.flatten_all())
                    .map_err(|e| e.to_string())
            };
            let parts = [get("m")?, get("v")?, get("vmax")?];
            new_state.push(Tensor::cat(&parts, 0).map_err(|e| e.to_string())?);
        }
        for (s, state) in self.slots.iter_mut().zip(new_state) {
            s.state = state;
        }
        self.step = step;
        Ok(())
    }
}

/// Every variable of a `VarMap` with its name, sorted by name (a `VarMap` iterates in hash order).
pub fn sorted_vars(varmap: &VarMap) -> Vec<(String, Var)> {
    let data = varmap.data().lock().expect("VarMap lock poisoned");
    let mut vars: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    vars
}

impl Optimizer for AmsGrad {
    type Config = AmsGradConfig;

    fn new(vars: Vec<Var>, config: AmsGradConfig) -> candle_core::Result<Self> {
        let named = vars
            .into_iter()
            .enumerate()
            .map(|(i, v)| (format!("var{i}"), v))
            .collect();
        Self::new_named(named, config)
    }

    fn step(&mut self, grads: &GradStore) -> candle_core::Result<()> {
        self.update(grads, true)
    }

    fn learning_rate(&self) -> f64 {
        self.config.lr
    }

    fn set_learning_rate(&mut self, lr: f64) {
        self.config.lr = lr
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use vo_kernels::amsgrad::CHUNK;

    fn cfg() -> AmsGradConfig {
        AmsGradConfig {
            lr: 0.1,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }

    /// Loss Σ c_i·p_i² so the gradient 2·c_i·p_i is known in closed form.
    fn quad_loss(p: &Var, c: &Tensor) -> Tensor {
        (p.as_tensor().sqr().unwrap() * c)
            .unwrap()
            .sum_all()
            .unwrap()
    }

    #[test]
    fn two_steps_match_hand_computation() {
        let dev = Device::Cpu;
        let p0 = [1.0f64, -2.0];
        let c = [0.5f64, 3.0];
        let p = Var::new(&p0, &dev).unwrap();
        let ct = Tensor::new(&c, &dev).unwrap();
        let mut opt = AmsGrad::new(vec![p.clone()], cfg()).unwrap();
        // Hand computation of the same recurrence, element by element.
        let (b1, b2, lr, eps) = (0.9f64, 0.999f64, 0.1f64, 1e-8f64);
        let mut want = p0;
        let mut m = [0.0; 2];
        let mut v = [0.0; 2];
        let mut vmax = [0.0; 2];
        for t in 1..=2 {
            opt.backward_step(&quad_loss(&p, &ct)).unwrap();
            for i in 0..2 {
                let g = 2.0 * c[i] * want[i];
                m[i] = b1 * m[i] + (1.0 - b1) * g;
                v[i] = b2 * v[i] + (1.0 - b2) * g * g;
                vmax[i] = f64::max(vmax[i], v[i]);
                let denom = vmax[i].sqrt() / (1.0 - b2.powi(t)).sqrt() + eps;
                want[i] -= lr / (1.0 - b1.powi(t)) * m[i] / denom;
            }
            let got: Vec<f64> = p.to_vec1().unwrap();
            for i in 0..2 {
                assert!(
                    (got[i] - want[i]).abs() < 1e-12,
                    "step {t}: {got:?} vs {want:?}"
                );
            }
        }
        assert_eq!(opt.step_count(), 2);
    }

    #[test]
    fn in_place_kernels_match_the_tensor_op_form() {
        for dtype in [DType::F32, DType::F64] {
            let dev = Device::Cpu;
            let n = 3 * CHUNK + 17;
            let init: Vec<f64> = (0..n)
                .map(|i| ((i * 7919) % 1000) as f64 / 250.0 - 2.0)
                .collect();
            let make = || {
                Var::from_tensor(
                    &Tensor::new(init.as_slice(), &dev)
                        .unwrap()
                        .to_dtype(dtype)
                        .unwrap(),
                )
                .unwrap()
            };
            let (a, b) = (make(), make());
            let c: Vec<f64> = (0..n)
                .map(|i| ((i * 104729) % 97) as f64 / 30.0 - 1.0)
                .collect();
            let ct = Tensor::new(c.as_slice(), &dev)
                .unwrap()
                .to_dtype(dtype)
                .unwrap();
            let mut fused = AmsGrad::new_named(vec![("w".into(), a.clone())], cfg()).unwrap();
            let mut plain = AmsGrad::new_named(vec![("w".into(), b.clone())], cfg()).unwrap();
            for _ in 0..4 {
                let ga = quad_loss(&a, &ct).backward().unwrap();
                fused.update(&ga, true).unwrap();
                let gb = quad_loss(&b, &ct).backward().unwrap();
                plain.update(&gb, false).unwrap();
            }
            let tol = if dtype == DType::F32 { 1e-5 } else { 1e-12 };
            let diff = |x: &Tensor, y: &Tensor| {
                (x - y)
                    .unwrap()
                    .abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_dtype(DType::F64)
                    .unwrap()
                    .to_scalar::<f64>()
                    .unwrap()
            };
            assert!(diff(a.as_tensor(), b.as_tensor()) < tol, "{dtype:?} params");
            assert!(
                diff(&fused.slots[0].state, &plain.slots[0].state) < tol,
                "{dtype:?} moments"
            );
            // The variables actually moved.
            assert!(
                diff(
                    a.as_tensor(),
                    &Tensor::new(init.as_slice(), &dev)
                        .unwrap()
                        .to_dtype(dtype)
                        .unwrap()
                ) > 1e-3
            );
        }
    }

    #[test]
    fn v_max_never_decreases() {
        // A large gradient then a small one: plain Adam's v shrinks, AMSGrad keeps v̂ at its max.
        let dev = Device::Cpu;
        let p = Var::new(&[1.0f64], &dev).unwrap();
        let mut opt = AmsGrad::new(vec![p.clone()], cfg()).unwrap();
        opt.backward_step(&(p.as_tensor() * 100.0).unwrap().sum_all().unwrap())
            .unwrap();
        let after_big = opt.slots[0].moment(2).unwrap().to_vec1::<f64>().unwrap()[0];
        for _ in 0..5 {
            opt.backward_step(&(p.as_tensor() * 0.01).unwrap().sum_all().unwrap())
                .unwrap();
        }
        let v = opt.slots[0].moment(1).unwrap().to_vec1::<f64>().unwrap()[0];
        let vmax = opt.slots[0].moment(2).unwrap().to_vec1::<f64>().unwrap()[0];
        assert!(
            v < after_big && (vmax - after_big).abs() < 1e-12,
            "v {v}, vmax {vmax}"
        );
    }

    #[test]
    fn save_restore_continues_identically() {
        let dev = Device::Cpu;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("opt.safetensors");
        let ct = Tensor::new(&[0.5f64, 3.0, -1.0], &dev).unwrap();
        let init = [1.0f64, -2.0, 0.3];
        let a = Var::new(&init, &dev).unwrap();
        let mut opt_a = AmsGrad::new_named(vec![("w".into(), a.clone())], cfg()).unwrap();
        for _ in 0..3 {
            opt_a.backward_step(&quad_loss(&a, &ct)).unwrap();
        }
        opt_a.save(&path).unwrap();
        // A fresh optimiser over a copy of the parameters, restored from disk.
        let b = Var::new(a.to_vec1::<f64>().unwrap().as_slice(), &dev).unwrap();
        let mut opt_b = AmsGrad::new_named(vec![("w".into(), b.clone())], cfg()).unwrap();
        opt_b.load(&path).unwrap();
        assert_eq!(opt_b.step_count(), 3);
        for _ in 0..3 {
            opt_a.backward_step(&quad_loss(&a, &ct)).unwrap();
            opt_b.backward_step(&quad_loss(&b, &ct)).unwrap();
        }
        assert_eq!(a.to_vec1::<f64>().unwrap(), b.to_vec1::<f64>().unwrap());
    }

    #[test]
    fn load_rejects_other_variables_and_bad_files() {
        let dev = Device::Cpu;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("opt.safetensors");
        let a = Var::new(&[1.0f64, 2.0], &dev).unwrap();
        AmsGrad::new_named(vec![("w".into(), a)], cfg())
            .unwrap()
            .save(&path)
            .unwrap();
        let b = Var::new(&[1.0f64, 2.0, 3.0], &dev).unwrap();
        let mut opt = AmsGrad::new_named(vec![("w".into(), b)], cfg()).unwrap();
        let err = opt.load(&path).unwrap_err().to_string();
        assert!(
            err.contains("opt.safetensors") && err.contains("shape [2]"),
            "{err}"
        );
        let c = Var::new(&[1.0f64, 2.0], &dev).unwrap();
        let mut opt = AmsGrad::new_named(vec![("other".into(), c)], cfg()).unwrap();
        let err = opt.load(&path).unwrap_err().to_string();
        assert!(err.contains("missing `m.other`"), "{err}");
        let junk = dir.path().join("junk.safetensors");
        std::fs::write(&junk, b"not a safetensors file").unwrap();
        let err = opt.load(&junk).unwrap_err().to_string();
        assert!(err.contains("junk.safetensors"), "{err}");
    }
}
