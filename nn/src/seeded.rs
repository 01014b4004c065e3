//! Fresh weights drawn from a seeded generator, so that a training run is repeatable.
//!
//! candle draws a `VarMap`'s fresh variables from its device's generator, and the CPU device's
//! cannot be seeded (`Device::set_seed` refuses): two runs of the same training command would
//! start from different weights. [`var_builder`] gives a `VarBuilder` over a `VarMap` that
//! draws each new variable from a generator seeded by the run's seed and the variable's name,
//! with the distribution its `Init` hint asks for, so the weights depend on neither the order
//! in which the model creates them nor on anything but the seed.

use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

/// A `VarBuilder` that reads `map`'s variables and adds the missing ones, drawn from
/// generators seeded by `seed` and each variable's name.
pub fn var_builder(map: &VarMap, seed: u64, dtype: DType, device: &Device) -> VarBuilder<'static> {
    VarBuilder::from_backend(
        Box::new(SeededVarMap {
            map: map.clone(),
            seed,
        }),
        dtype,
        device.clone(),
    )
}

/// `VarMap`'s own backend with its random draws replaced by seeded ones.
struct SeededVarMap {
    map: VarMap,
    seed: u64,
}

impl SimpleBackend for SeededVarMap {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        if !self
            .map
            .data()
            .lock()
            .expect("not poisoned")
            .contains_key(name)
        {
            let values = draw(
                &s,
                h,
                &mut StdRng::seed_from_u64(name_seed(self.seed, name)),
            );
            let tensor = Tensor::from_vec(values, s.clone(), dev)?.to_dtype(dtype)?;
            self.map
                .data()
                .lock()
                .expect("not poisoned")
                .insert(name.to_string(), Var::from_tensor(&tensor)?);
        }
        // `VarMap::get` finds the variable and checks its shape.
        self.map.get(s, name, h, dtype, dev)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> Result<Tensor> {
        self.map.get_unchecked(name, dtype, dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.map.contains_tensor(name)
    }
}

/// The generator seed of variable `name` in a run seeded with `seed`: FNV-1a over the name,
/// started from the run's seed, so that names and seeds both spread over all 64 bits.
fn name_seed(seed: u64, name: &str) -> u64 {
    name.bytes().fold(
        0xcbf2_9ce4_8422_2325 ^ seed.wrapping_mul(0x9e37_79b9_7f4a_7c15),
        |h, b| (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3),
    )
}

/// `shape`'s values under `init`, as candle's `Init::var` defines each distribution.
fn draw(shape: &Shape, init: Init, rng: &mut StdRng) -> Vec<f32> {
    let n = shape.elem_count();
    let uniform = |rng: &mut StdRng, lo: f64, up: f64| -> Vec<f32> {
        (0..n).map(|_| rng.random_range(lo..up) as f32).collect()
    };
    let normal = |rng: &mut StdRng, mean: f64, stdev: f64| -> Vec<f32> {
        (0..n)
            .map(|_| (mean + stdev * rng.sample::<f64, _>(StandardNormal)) as f32)
            .collect()
    };
    match init {
        Init::Const(c) => vec![c as f32; n],
        Init::Uniform { lo, up } => uniform(rng, lo, up),
        Init::Randn { mean, stdev } => normal(rng, mean, stdev),
        Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
            match dist {
                candle_nn::init::NormalOrUniform::Uniform => {
                    let bound = 3f64.sqrt() * std;
                    uniform(rng, -bound, bound)
                }
                candle_nn::init::NormalOrUniform::Normal => normal(rng, 0.0, std),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn weights(seed: u64) -> (Tensor, Tensor, Tensor) {
        let map = VarMap::new();
        let vb = var_builder(&map, seed, DType::F32, &Device::Cpu);
        let linear = candle_nn::linear(64, 32, vb.pp("layer")).unwrap();
        let normal = vb
            .get_with_hints(
                (4000,),
                "normal",
                Init::Randn {
                    mean: 1.0,
                    stdev: 2.0,
                },
            )
            .unwrap();
        (
            linear.weight().clone(),
            linear.bias().unwrap().clone(),
            normal,
        )
    }

    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1().unwrap()
    }

    #[test]
    fn the_same_seed_gives_the_same_weights_and_another_seed_others() {
        let (w0, b0, n0) = weights(7);
        let (w1, b1, n1) = weights(7);
        assert_eq!(values(&w0), values(&w1));
        assert_eq!(values(&b0), values(&b1));
        assert_eq!(values(&n0), values(&n1));
        let (w2, _, n2) = weights(8);
        assert_ne!(values(&w0), values(&w2));
        assert_ne!(values(&n0), values(&n2));
    }

    fn mean_and_stdev(xs: &[f32]) -> (f32, f32) {
        let mean = xs.iter().sum::<f32>() / xs.len() as f32;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / xs.len() as f32;
        (mean, var.sqrt())
    }

    #[test]
    fn draws_follow_the_init_hint() {
        let (w, b, n) = weights(3);
        // candle's linear layer: Kaiming normal weights over the fan-in with the ReLU gain
        // (stdev sqrt(2) / sqrt(64)), and the bias uniform within 1 / sqrt(64).
        let (mean, stdev) = mean_and_stdev(&values(&w));
        assert!(mean.abs() < 0.02, "mean {mean}");
        assert!((stdev - 2f32.sqrt() / 8.0).abs() < 0.02, "stdev {stdev}");
        let b = values(&b);
        assert!(b.iter().all(|x| x.abs() <= 1.0 / 8.0));
        assert!(b.iter().any(|x| x.abs() > 0.05));
        let (mean, stdev) = mean_and_stdev(&values(&n));
        assert!((mean - 1.0).abs() < 0.1, "mean {mean}");
        assert!((stdev - 2.0).abs() < 0.1, "stdev {stdev}");
    }

    #[test]
    fn variables_already_in_the_map_are_kept() {
        let map = VarMap::new();
        let kept = Tensor::ones((2, 3), DType::F32, &Device::Cpu).unwrap();
        map.data()
            .lock()
            .unwrap()
            .insert("w".into(), Var::from_tensor(&kept).unwrap());
        let vb = var_builder(&map, 0, DType::F32, &Device::Cpu);
        let got = vb.get_with_hints((2, 3), "w", Init::Const(0.0)).unwrap();
        assert_eq!(values(&got), vec![1.0; 6]);
        assert!(vb.get_with_hints((3, 2), "w", Init::Const(0.0)).is_err());
    }
}
