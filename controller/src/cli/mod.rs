//! The subcommands of `navheads-robot`.

pub mod costmap_replay;
pub mod policy_eval;

use std::collections::HashMap;
use std::path::Path;

use anyhow::{Context, bail};
use candle_core::{Device, Tensor};

/// All tensors of a safetensors file, on the CPU.
pub fn load_tensors(path: &Path) -> anyhow::Result<HashMap<String, Tensor>> {
    candle_core::safetensors::load(path, &Device::Cpu)
        .with_context(|| format!("reading safetensors file {}", path.display()))
}

/// The tensor `name` of `file`, checked against `dims` (`None` = any size on that axis).
pub fn take<'a>(
    tensors: &'a HashMap<String, Tensor>,
    file: &Path,
    name: &str,
    dims: &[Option<usize>],
) -> anyhow::Result<&'a Tensor> {
    let Some(t) = tensors.get(name) else {
        bail!("{}: no tensor named `{name}`", file.display());
    };
    let got = t.dims();
    let fits =
        got.len() == dims.len() && got.iter().zip(dims).all(|(g, d)| d.is_none_or(|d| *g == d));
    if !fits {
        let want: Vec<String> = dims
            .iter()
            .map(|d| d.map_or("_".to_string(), |d| d.to_string()))
            .collect();
        bail!(
            "{}: tensor `{name}` has shape {got:?}, expected [{}]",
            file.display(),
            want.join(", ")
        );
    }
    Ok(t)
}
