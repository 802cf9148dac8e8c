//! θ (and any extra tensors) as safetensors bytes and files, with the
//! metadata that rebuilds everything else.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Result, Tensor};
use candle_nn::VarMap;

/// An extra tensor to store next to the weights: name, shape, values.
pub type Extra = (String, Vec<usize>, Vec<f32>);

/// Writes a var map, and `extra` tensors, as safetensors with metadata.
pub fn save_vars(
    vars: &VarMap,
    extra: &[Extra],
    path: &Path,
    metadata: HashMap<String, String>,
) -> Result<()> {
    let bytes = vars_bytes(vars, extra, metadata)?;
    // Whole or not at all: a process killed while writing leaves the old
    // file (a worker resumes a crashed learner from it).
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = std::path::PathBuf::from(tmp);
    let written = (|| {
        use std::io::Write;
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(&bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written?;
    Ok(())
}

/// A var map, and `extra` tensors, as the bytes of a safetensors file.
pub fn vars_bytes(
    vars: &VarMap,
    extra: &[Extra],
    metadata: HashMap<String, String>,
) -> Result<Vec<u8>> {
    let data = crate::vars::lock(vars);
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let bytes =
        |values: &[f32]| -> Vec<u8> { values.iter().flat_map(|v| v.to_le_bytes()).collect() };
    let mut owned: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for name in names {
        let t = data[name].as_tensor();
        let values = t.flatten_all()?.to_vec1::<f32>()?;
        owned.push((name.clone(), t.dims().to_vec(), bytes(&values)));
    }
    for (name, shape, values) in extra {
        if data.contains_key(name) || shape.iter().product::<usize>() != values.len() {
            candle_core::bail!("extra tensor '{name}' clashes with a weight or its shape");
        }
        owned.push((name.clone(), shape.clone(), bytes(values)));
    }
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = owned
        .iter()
        .map(|(name, shape, bytes)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), bytes)
                .map(|v| (name.clone(), v))
                .map_err(candle_core::Error::wrap)
        })
        .collect::<Result<_>>()?;
    safetensors::serialize(views, Some(metadata)).map_err(candle_core::Error::wrap)
}

/// Reads a safetensors file: its f32 tensors and metadata.
pub fn load_file(path: &Path) -> Result<(HashMap<String, Tensor>, HashMap<String, String>)> {
    load_bytes(&std::fs::read(path)?)
}

/// The metadata of a safetensors file, reading only its header.
pub fn read_metadata(bytes: &[u8]) -> Result<HashMap<String, String>> {
    let (_, meta) =
        safetensors::SafeTensors::read_metadata(bytes).map_err(candle_core::Error::wrap)?;
    Ok(meta.metadata().clone().unwrap_or_default())
}

/// Reads the bytes of a safetensors file: its f32 tensors and metadata.
pub fn load_bytes(bytes: &[u8]) -> Result<(HashMap<String, Tensor>, HashMap<String, String>)> {
    let st = safetensors::SafeTensors::deserialize(bytes).map_err(candle_core::Error::wrap)?;
    let (_, meta) =
        safetensors::SafeTensors::read_metadata(bytes).map_err(candle_core::Error::wrap)?;
    let mut tensors = HashMap::new();
    for (name, view) in st.tensors() {
        if view.dtype() != safetensors::Dtype::F32 {
            candle_core::bail!("tensor '{name}' is {:?}, not F32", view.dtype());
        }
        let values: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        tensors.insert(name, Tensor::from_vec(values, view.shape(), &Device::Cpu)?);
    }
    Ok((tensors, meta.metadata().clone().unwrap_or_default()))
}
