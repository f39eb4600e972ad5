//! Deterministic, seedable variable creation (candle's own CPU RNG cannot be seeded).
//!
//! [`seeded_var_builder`] gives a `VarBuilder` whose missing variables are created in a
//! `VarMap` and filled from [`Pcg32`] streams keyed by (seed, variable name): the same seed gives
//! the same weights whatever the construction order, and checkpoints load into the same `VarMap`
//! (`VarMap::load` after building the model).

use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::{var_builder::SimpleBackend, Init, VarBuilder, VarMap};
use vo_geometry::rng::Pcg32;

/// FNV-1a hash of a variable name: the RNG stream of that variable.
fn name_stream(name: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in name.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// The values an init hint asks for, drawn from `rng`.
fn init_values(init: Init, shape: &Shape, rng: &mut Pcg32) -> Vec<f64> {
    let n = shape.elem_count();
    match init {
        Init::Const(c) => vec![c; n],
        Init::Uniform { lo, up } => (0..n).map(|_| rng.range(lo, up)).collect(),
        Init::Randn { mean, stdev } => (0..n).map(|_| mean + stdev * rng.normal()).collect(),
        Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
            match dist {
                candle_nn::init::NormalOrUniform::Uniform => {
                    let bound = 3f64.sqrt() * std;
                    (0..n).map(|_| rng.range(-bound, bound)).collect()
                }
                candle_nn::init::NormalOrUniform::Normal => {
                    (0..n).map(|_| std * rng.normal()).collect()
                }
            }
        }
    }
}

/// A `VarMap`-backed store whose new variables are drawn from seeded [`Pcg32`] streams.
#[derive(Clone)]
pub struct SeededInit {
    varmap: VarMap,
    seed: u64,
}

impl SeededInit {
    /// Creates the store over `varmap` (shared: variables land in the caller's map).
    pub fn new(varmap: &VarMap, seed: u64) -> Self {
        SeededInit {
            varmap: varmap.clone(),
            seed,
        }
    }
}

impl SimpleBackend for SeededInit {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let mut data = self.varmap.data().lock().map_err(|_| {
            candle_core::Error::Msg(format!("variable store poisoned while creating {name}"))
        })?;
        if let Some(var) = data.get(name) {
            if var.shape() != &s {
                candle_core::bail!(
                    "variable {name} exists with shape {:?}, requested {:?}",
                    var.shape(),
                    s
                );
            }
            return Ok(var.as_tensor().clone());
        }
        let mut rng = Pcg32::new(self.seed, name_stream(name));
        let vals = init_values(h, &s, &mut rng);
        let t = Tensor::from_vec(vals, s, dev)?.to_dtype(dtype)?;
        let var = Var::from_tensor(&t)?;
        let out = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(out)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let data = self.varmap.data().lock().map_err(|_| {
            candle_core::Error::Msg(format!("variable store poisoned while reading {name}"))
        })?;
        match data.get(name) {
            Some(v) => v.as_tensor().to_dtype(dtype)?.to_device(dev),
            None => candle_core::bail!("variable {name} does not exist (shape unknown)"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap
            .data()
            .lock()
            .map(|d| d.contains_key(name))
            .unwrap_or(false)
    }
}

/// A `VarBuilder` creating missing variables in `varmap`, deterministically from `seed`.
pub fn seeded_var_builder(
    varmap: &VarMap,
    seed: u64,
    dtype: DType,
    device: &Device,
) -> VarBuilder<'static> {
    VarBuilder::from_backend(
        Box::new(SeededInit::new(varmap, seed)),
        dtype,
        device.clone(),
    )
}

/// Xavier-uniform (Glorot) bound for a conv weight: `sqrt(6 / (fan_in + fan_out))` with
/// `fan = channels · kh · kw` (the same for a transposed conv, whose fans are swapped).
pub fn xavier_uniform(c_in: usize, c_out: usize, kh: usize, kw: usize) -> Init {
    let bound = (6.0 / ((c_in + c_out) * kh * kw) as f64).sqrt();
    Init::Uniform {
        lo: -bound,
        up: bound,
    }
}

/// True for BatchNorm running statistics: state saved in checkpoints, not trained.
pub fn is_running_stat(name: &str) -> bool {
    name.ends_with(".running_mean") || name.ends_with(".running_var")
}

/// All variables of `varmap`, sorted by name (a stable order for optimiser state).
pub fn named_vars(varmap: &VarMap) -> Vec<(String, Var)> {
    let data = match varmap.data().lock() {
        Ok(d) => d,
        Err(p) => p.into_inner(),
    };
    let mut v: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// The trainable variables (everything but BatchNorm running statistics), sorted by name.
pub fn trainable_vars(varmap: &VarMap) -> Vec<(String, Var)> {
    named_vars(varmap)
        .into_iter()
        .filter(|(n, _)| !is_running_stat(n))
        .collect()
}

/// Number of trainable scalars (the published parameter counts).
pub fn trainable_param_count(varmap: &VarMap) -> usize {
    trainable_vars(varmap)
        .iter()
        .map(|(_, v)| v.as_tensor().elem_count())
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use vo_kernels::testutil::values;

    #[test]
    fn same_seed_same_values_any_order() {
        let dev = Device::Cpu;
        let a = VarMap::new();
        let vb = seeded_var_builder(&a, 7, DType::F32, &dev);
        let x1 = vb.get_with_hints((3, 4), "x.weight", xavier_uniform(4, 3, 1, 1));
        let y1 = vb.get_with_hints(5, "y.bias", Init::Const(0.0));
        let b = VarMap::new();
        let vb = seeded_var_builder(&b, 7, DType::F32, &dev);
        // Reverse construction order: values depend on (seed, name) only.
        let y2 = vb.get_with_hints(5, "y.bias", Init::Const(0.0));
        let x2 = vb.get_with_hints((3, 4), "x.weight", xavier_uniform(4, 3, 1, 1));
        assert_eq!(values(&x1.unwrap()), values(&x2.unwrap()));
        assert_eq!(values(&y1.unwrap()), vec![0.0; 5]);
        assert_eq!(values(&y2.unwrap()), vec![0.0; 5]);
        let c = VarMap::new();
        let vb = seeded_var_builder(&c, 8, DType::F32, &dev);
        let x3 = vb
            .get_with_hints((3, 4), "x.weight", xavier_uniform(4, 3, 1, 1))
            .unwrap();
        let xa = vb_value(&a, "x.weight");
        assert_ne!(xa, values(&x3));
        let bound = (6.0f64 / 7.0).sqrt();
        assert!(xa.iter().all(|v| v.abs() <= bound));
        assert!(xa.iter().any(|v| v.abs() > 0.1 * bound));
    }

    fn vb_value(vm: &VarMap, name: &str) -> Vec<f64> {
        let d = vm.data().lock().unwrap();
        values(d.get(name).unwrap().as_tensor())
    }

    #[test]
    fn existing_variable_is_reused_and_shape_checked() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = seeded_var_builder(&vm, 1, DType::F64, &dev);
        let a = vb.get_with_hints(3, "w", Init::Const(2.0)).unwrap();
        let b = vb.get_with_hints(3, "w", Init::Const(5.0)).unwrap();
        assert_eq!(values(&a), values(&b));
        let e = vb
            .get_with_hints(4, "w", Init::Const(2.0))
            .unwrap_err()
            .to_string();
        assert!(e.contains("variable w exists with shape"), "{e}");
        let e = vb.get_unchecked("nope").unwrap_err().to_string();
        assert!(e.contains("variable nope does not exist"), "{e}");
        assert!(vb.contains_tensor("w"));
    }

    #[test]
    fn running_stats_are_not_trainable() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = seeded_var_builder(&vm, 1, DType::F32, &dev);
        let _bn = candle_nn::batch_norm(4, 1e-5, vb.pp("bn")).unwrap();
        assert_eq!(named_vars(&vm).len(), 4);
        let names: Vec<String> = trainable_vars(&vm).into_iter().map(|(n, _)| n).collect();
        assert_eq!(names, vec!["bn.bias".to_string(), "bn.weight".to_string()]);
        assert_eq!(trainable_param_count(&vm), 8);
    }
}
