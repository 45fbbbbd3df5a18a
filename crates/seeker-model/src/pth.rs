//! PyTorch checkpoints (`.pth`, `.pt`, any container `torch.save` has written) read with
//! burn's `pytorch-reader`: the pickle is parsed, never executed, and tensors come back as
//! f32 by name.

use std::collections::BTreeMap;
use std::path::Path;

use burn::store::pytorch_reader::{DType, PytorchReader, Tensor};

use crate::error::{Result, SeekerError};

/// Tensors by name: (shape, values).
pub type NamedTensors = BTreeMap<String, (Vec<usize>, Vec<f32>)>;

/// One tensor's values as f32 (f16, bf16 and f64 converted); a non-float or non-finite
/// tensor is refused naming it.
pub fn to_f32(path: &Path, t: &Tensor) -> Result<Vec<f32>> {
    let bytes = t
        .read()
        .map_err(|e| SeekerError::file(path, format!("reading `{}`: {e}", t.name)))?;
    let v: Vec<f32> = match t.dtype() {
        DType::F32 => bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        DType::F64 => bytes
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(std::array::from_fn(|i| c[i])) as f32)
            .collect(),
        DType::F16 => bytes
            .chunks_exact(2)
            .map(|c| burn::tensor::f16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        DType::BF16 => bytes
            .chunks_exact(2)
            .map(|c| burn::tensor::bf16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        other => {
            return Err(SeekerError::file(
                path,
                format!(
                    "`{}` is {other:?}, expected a floating-point tensor",
                    t.name
                ),
            ))
        }
    };
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(SeekerError::file(
            path,
            format!("`{}`: value {i} is not finite", t.name),
        ));
    }
    Ok(v)
}

/// Every floating-point tensor of a checkpoint (`state_dict` / `model` wrappers seen
/// through); integer buffers such as BatchNorm's `num_batches_tracked` are left out.
pub fn read_all(path: &Path) -> Result<NamedTensors> {
    let reader = open(path)?;
    let mut out = NamedTensors::new();
    for (name, t) in reader.tensors() {
        if matches!(
            t.dtype(),
            DType::F32 | DType::F64 | DType::F16 | DType::BF16
        ) {
            out.insert(name.clone(), (t.shape().to_vec(), to_f32(path, t)?));
        }
    }
    if out.is_empty() {
        return Err(SeekerError::file(path, "holds no floating-point tensors"));
    }
    Ok(out)
}

/// Opens a checkpoint, seeing through a `state_dict`/`model`/`model_state_dict` wrapper.
pub fn open(path: &Path) -> Result<PytorchReader> {
    open_wrapped(path).map(|(reader, _)| reader)
}

/// [`open`], and the wrapper key it saw through, if any.
pub fn open_wrapped(path: &Path) -> Result<(PytorchReader, Option<&'static str>)> {
    let err = |e: String| SeekerError::file(path, e);
    let reader = PytorchReader::new(path)
        .map_err(|e| err(format!("not a readable PyTorch checkpoint: {e}").replace('\n', " ")))?;
    for top in ["state_dict", "model", "model_state_dict"] {
        let p = format!("{top}.");
        if !reader.is_empty() && reader.keys().iter().all(|k| k.starts_with(&p)) {
            let inner = PytorchReader::with_top_level_key(path, top)
                .map_err(|e| err(format!("reading its `{top}`: {e}")))?;
            return Ok((inner, Some(top)));
        }
    }
    Ok((reader, None))
}
