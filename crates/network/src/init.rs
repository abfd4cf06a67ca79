//! Deterministic random weights, for tests and fixtures: not a trained model, but scaled
//! so that activations stay O(1) through every layer and no channel is a copy of another.

use crate::config::Config;
use crate::model::{recorded_tensors, Init};
use crate::HostTensor;

/// splitmix64 (Steele, Lea, Flood 2014): a tiny, well-mixed 64-bit generator.
#[derive(Debug, Clone)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        SplitMix64 { state: seed }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1) with 53 random bits.
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Standard normal by Box-Muller (one draw per pair of uniforms).
    pub fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.uniform(); // (0, 1]
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

/// FNV-1a of a tensor name: each tensor gets its own stream, so adding a tensor to the
/// format leaves the values of all others unchanged.
fn fnv1a(name: &str) -> u64 {
    name.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3))
}

/// Deterministic random weights for `config`: exactly the tensors of
/// [`crate::expected_tensors`], in that order, each drawn from the initialisation its
/// module's constructor gives it ([`Init`]). Linear and conv weights are N(0, 1/fan_in),
/// LayerScale gammas 0.1 ± 0.02, norm weights 1 ± 0.05, biases N(0, 0.02²), BatchNorm
/// variances log-normal around 1.
pub fn init_weights(config: &Config, seed: u64) -> Vec<(String, HostTensor)> {
    recorded_tensors(config)
        .into_iter()
        .map(|(name, shape, init)| {
            let mut rng = SplitMix64::new(seed ^ fnv1a(&name));
            let n = shape.iter().product();
            let data = (0..n)
                .map(|_| {
                    let z = rng.normal();
                    (match init {
                        Init::Normal { mean, std } => mean + std * z,
                        Init::LogNormal { std } => (std * z).exp(),
                    }) as f32
                })
                .collect();
            (name, HostTensor::new(shape, data))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splitmix_matches_the_reference_sequence() {
        // First outputs of splitmix64 seeded with 0 (reference C implementation).
        let mut r = SplitMix64::new(0);
        assert_eq!(r.next_u64(), 0xe220_a839_7b1d_cdaf);
        assert_eq!(r.next_u64(), 0x6e78_9e6a_a1b9_65f4);
        let mut r = SplitMix64::new(1);
        let xs: Vec<f64> = (0..20000).map(|_| r.normal()).collect();
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let var = xs.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / xs.len() as f64;
        assert!(mean.abs() < 0.03 && (var - 1.0).abs() < 0.05, "{mean} {var}");
    }

    #[test]
    fn init_is_deterministic_and_seed_dependent() {
        let c = Config::tiny();
        let a = init_weights(&c, 11);
        assert_eq!(a, init_weights(&c, 11));
        assert_ne!(a, init_weights(&c, 12));
        let var = a.iter().find(|t| t.0 == "matcher.bn1.running_var").unwrap();
        assert!(var.1.data.iter().all(|v| *v > 0.0));
        let w = a.iter().find(|t| t.0 == "encoder.blocks.0.mlp.fc2.weight").unwrap();
        let std = (w.1.data.iter().map(|v| (*v as f64).powi(2)).sum::<f64>() / w.1.numel() as f64).sqrt();
        assert!((std * 16.0 - 1.0).abs() < 0.05, "{std}"); // fan_in 256
    }
}
