//! One network's weights under the paper code's tensor names, as f32, independent of any
//! framework: what [`super::CpuActor`] packs, what the lab's candle networks are built from, and
//! what ships inside the robot binary.

use std::collections::BTreeMap;
use std::path::Path;

use super::{ACTION_DIM, CNN_FEATURES, PolicyError, parameter_shapes};
use crate::init::uniform_fan_in;
use crate::tensors::TensorFile;

/// Gain of the pursuit actor ([`NetworkWeights::pursuit`]) that the demo and the end-to-end tests
/// drive with: a = tanh(40 · d / 20 m) = tanh(2 · d/m), so full speed from about a metre out and a
/// gentle arrival inside the 0.10–0.15 m tolerances.
pub const PURSUIT_GAIN: f32 = 40.0;

/// The shipped actor (`controller/policy/actor.safetensors`, f16, 9.8 MB), embedded so an
/// installed binary needs no file beside it. How it was trained: `lab/policy/README.md`.
pub const SHIPPED_ACTOR: &[u8] = include_bytes!("../../policy/actor.safetensors");

/// The weights of an actor (`out_dim` 2) or a critic (`out_dim` 1): every tensor of
/// [`parameter_shapes`], checked for shape when loaded.
#[derive(Debug, Clone, PartialEq)]
pub struct NetworkWeights {
    out_dim: usize,
    tensors: BTreeMap<String, Vec<f32>>,
}

impl NetworkWeights {
    /// From a safetensors file; `prefix` selects a sub-tree (e.g. `"policy"` for a converted skrl
    /// checkpoint, `""` for a bare one). Extra tensors are ignored, as the paper's
    /// `load_state_dict(strict=False)` ignores `log_std_parameter`. f16, bf16, f32 and f64 load.
    pub fn load(path: &Path, prefix: &str, out_dim: usize) -> Result<Self, PolicyError> {
        Self::from_file(&TensorFile::open(path)?, prefix, out_dim)
    }

    /// The shipped actor ([`SHIPPED_ACTOR`]).
    pub fn shipped_actor() -> Self {
        let file = TensorFile::from_bytes(SHIPPED_ACTOR.to_vec(), Path::new("<shipped actor>"))
            .expect("the shipped actor is a safetensors file (tested)");
        Self::from_file(&file, "", ACTION_DIM).expect("the shipped actor has every tensor (tested)")
    }

    /// From an open safetensors file (`prefix` as for [`NetworkWeights::load`]).
    pub fn from_file(file: &TensorFile, prefix: &str, out_dim: usize) -> Result<Self, PolicyError> {
        let mut tensors = BTreeMap::new();
        for (name, shape) in parameter_shapes(out_dim) {
            let full = if prefix.is_empty() {
                name.clone()
            } else {
                format!("{prefix}.{name}")
            };
            let dims: Vec<Option<usize>> = shape.iter().copied().map(Some).collect();
            let (_, values) = file.f32(&full, &dims)?;
            tensors.insert(name, values);
        }
        Ok(Self { out_dim, tensors })
    }

    /// Seeded untrained weights (see [`crate::init`]): element for element what the lab's
    /// seeded candle networks start from.
    pub fn seeded(out_dim: usize, seed: u64) -> Self {
        let shapes = parameter_shapes(out_dim);
        let tensors = shapes
            .iter()
            .enumerate()
            .map(|(index, (name, shape))| {
                let len: usize = shape.iter().product();
                // Weights and biases alternate; a bias shares the fan-in of the weight before it.
                let fan_in = shapes[index & !1].1[1..].iter().product::<usize>();
                (
                    name.clone(),
                    uniform_fan_in(seed, index as u64, len, fan_in),
                )
            })
            .collect();
        Self { out_dim, tensors }
    }

    /// A hand-set actor in the trained network's shape: a = tanh(`gain` · s) on the encoded goal
    /// s (a₀ from its x, a₁ from its y), the costmap ignored. It drives straight at the goal,
    /// reversing when the goal is behind, and avoids nothing; end-to-end tests and the demo use it
    /// where the real pilot path must run with known behaviour.
    pub fn pursuit(gain: f32) -> Self {
        let mut tensors = BTreeMap::new();
        for (name, shape) in parameter_shapes(ACTION_DIM) {
            let len: usize = shape.iter().product();
            let cols = shape.get(1).copied().unwrap_or(1);
            let mut values = vec![0f32; len];
            let mut set = |row: usize, col: usize, v: f32| values[row * cols + col] = v;
            // ReLU layers carry ±x and ±y in units 0..4; the last layer recombines them.
            match name.as_str() {
                "net_state.0.weight" => {
                    for (unit, (axis, sign)) in [(0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0)]
                        .into_iter()
                        .enumerate()
                    {
                        set(unit, axis, sign);
                    }
                }
                "net_state.2.weight" | "net_fusion.2.weight" => (0..4).for_each(|u| set(u, u, 1.0)),
                "net_fusion.0.weight" => (0..4).for_each(|u| set(u, CNN_FEATURES + u, 1.0)),
                "net_fusion.4.weight" => {
                    for (row, unit, sign) in [(0, 0, 1.0), (0, 1, -1.0), (1, 2, 1.0), (1, 3, -1.0)]
                    {
                        set(row, unit, sign * gain);
                    }
                }
                _ => {}
            }
            tensors.insert(name, values);
        }
        Self {
            out_dim: ACTION_DIM,
            tensors,
        }
    }

    /// Weights from named values, e.g. a trained network's; the caller guarantees the shapes of
    /// [`parameter_shapes`] (the lab's candle networks have them by construction).
    #[cfg(feature = "candle")]
    pub(crate) fn from_parts(out_dim: usize, tensors: BTreeMap<String, Vec<f32>>) -> Self {
        Self { out_dim, tensors }
    }

    /// The same network with `f` applied to every value (e.g. rounding to f16).
    pub fn map_values(mut self, f: impl Fn(f32) -> f32) -> Self {
        self.tensors
            .values_mut()
            .for_each(|v| v.iter_mut().for_each(|x| *x = f(*x)));
        self
    }

    /// 2 for an actor, 1 for a critic.
    pub fn out_dim(&self) -> usize {
        self.out_dim
    }

    /// The values of tensor `name` (e.g. `net_cnn.0.weight`), row-major in its checkpoint shape.
    pub fn get(&self, name: &str) -> Option<&[f32]> {
        self.tensors.get(name).map(Vec::as_slice)
    }

    /// Every tensor with its shape, in [`parameter_shapes`] order.
    pub fn iter(&self) -> impl Iterator<Item = (String, Vec<usize>, &[f32])> {
        parameter_shapes(self.out_dim)
            .into_iter()
            .map(|(name, shape)| {
                let values = self.tensors[&name].as_slice();
                (name, shape, values)
            })
    }

    /// Weights and biases in the network.
    pub fn num_parameters(&self) -> usize {
        self.tensors.values().map(Vec::len).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::ACTOR_PARAMETERS;
    use crate::tensors::write_f32;

    #[test]
    fn the_shipped_actor_loads_with_every_tensor_in_f16() {
        let shipped = NetworkWeights::shipped_actor();
        assert_eq!(shipped.num_parameters(), ACTOR_PARAMETERS);
        let w = shipped.get("net_fusion.0.weight").unwrap();
        assert!(w.iter().all(|&v| half::f16::from_f32(v).to_f32() == v));
    }

    #[test]
    fn load_with_prefix_and_name_the_missing_tensor() {
        let dir = tempfile::tempdir().unwrap();
        let seeded = NetworkWeights::seeded(1, 9);
        let named: Vec<(String, Vec<usize>, &[f32])> = seeded
            .iter()
            .map(|(n, s, v)| (format!("value.{n}"), s, v))
            .collect();
        let path = dir.path().join("critic.safetensors");
        let refs: Vec<(&str, Vec<usize>, &[f32])> = named
            .iter()
            .map(|(n, s, v)| (n.as_str(), s.clone(), *v))
            .collect();
        write_f32(&path, &refs).unwrap();
        assert_eq!(NetworkWeights::load(&path, "value", 1).unwrap(), seeded);
        let err = NetworkWeights::load(&path, "", 1).unwrap_err().to_string();
        assert!(err.contains("net_cnn.0.weight"), "{err}");
        // An actor needs a 2-wide last layer: the critic's is named with its shape.
        let err = NetworkWeights::load(&path, "value", 2)
            .unwrap_err()
            .to_string();
        assert!(err.contains("net_fusion.4.weight"), "{err}");
    }

    #[test]
    fn pursuit_reads_only_the_goal() {
        let p = NetworkWeights::pursuit(3.0);
        assert_eq!(p.num_parameters(), ACTOR_PARAMETERS);
        assert!(p.get("net_cnn.0.weight").unwrap().iter().all(|&v| v == 0.0));
        assert_eq!(p.get("net_fusion.4.weight").unwrap()[0], 3.0);
    }
}
