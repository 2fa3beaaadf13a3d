//! The allow-list of pickle globals: the only Python names a `.pt` pickle may import (the tensor
//! and parameter rebuild functions, `collections.OrderedDict`, the storage types and dtypes,
//! `_codecs.encode` for bytes), each of which the pickle machine implements itself as a pure data
//! constructor. Any other global is refused with an error that names it, as soon as it is read:
//! this list is the security boundary, so it lives on its own.

use super::dtype::PtDtype;
use super::problem::Cx;
use crate::error::{LoadError, Result};

/// The allowed globals, each implemented here as a data constructor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) enum Global {
    RebuildTensorV2,
    RebuildTensor,
    RebuildParameter,
    RebuildParameterWithState,
    OrderedDict,
    StorageType(PtDtype),
    Dtype(PtDtype),
    /// `_codecs.encode(str, 'latin1')`: how protocol 2 spells a `bytes` object.
    CodecsEncode,
}

impl Global {
    pub(super) fn resolve(cx: &Cx, module: &str, name: &str) -> Result<Global> {
        let g = match (module, name) {
            ("torch._utils", "_rebuild_tensor_v2") => Global::RebuildTensorV2,
            ("torch._utils", "_rebuild_tensor") => Global::RebuildTensor,
            ("torch._utils", "_rebuild_parameter") => Global::RebuildParameter,
            ("torch._utils", "_rebuild_parameter_with_state") => Global::RebuildParameterWithState,
            ("collections", "OrderedDict") => Global::OrderedDict,
            ("_codecs", "encode") => Global::CodecsEncode,
            // Torch uses it only for the dtypes without a legacy storage type (float8, uint16, ...).
            ("torch._utils", "_rebuild_tensor_v3") => {
                return Err(cx.err(
                    format!(
                        "holds tensors of a dtype new in PyTorch 2 (float8, uint16, ...: saved by \
                         `torch._utils._rebuild_tensor_v3`), which this reader does not support (it reads {})",
                        supported_list()
                    ),
                    "convert those tensors to a supported dtype before saving, or convert the file to safetensors",
                ))
            }
            ("torch", n) => {
                if let Some(d) = PtDtype::ALL.iter().find(|d| d.storage_name() == n) {
                    Global::StorageType(*d)
                } else if let Some(d) = PtDtype::ALL.iter().find(|d| d.name() == n) {
                    Global::Dtype(*d)
                } else if n.ends_with("Storage") || UNSUPPORTED_DTYPES.contains(&n) {
                    return Err(cx.err(
                        format!(
                            "holds tensors of type `torch.{n}`, which this reader does not support (it reads {})",
                            supported_list()
                        ),
                        "convert those tensors to a supported dtype before saving, or convert the file to safetensors",
                    ));
                } else {
                    return Err(refusal(cx, module, name));
                }
            }
            _ => return Err(refusal(cx, module, name)),
        };
        Ok(g)
    }

    pub(super) fn describe(self) -> String {
        match self {
            Global::RebuildTensorV2 => "function torch._utils._rebuild_tensor_v2".into(),
            Global::RebuildTensor => "function torch._utils._rebuild_tensor".into(),
            Global::RebuildParameter => "function torch._utils._rebuild_parameter".into(),
            Global::RebuildParameterWithState => "function torch._utils._rebuild_parameter_with_state".into(),
            Global::OrderedDict => "type collections.OrderedDict".into(),
            Global::StorageType(d) => format!("type torch.{}", d.storage_name()),
            Global::Dtype(d) => format!("dtype torch.{}", d.name()),
            Global::CodecsEncode => "function _codecs.encode".into(),
        }
    }
}

/// Torch dtypes that are data, not code, but that this reader cannot return.
const UNSUPPORTED_DTYPES: &[&str] = &[
    "complex32",
    "complex64",
    "complex128",
    "float8_e4m3fn",
    "float8_e5m2",
    "float8_e4m3fnuz",
    "float8_e5m2fnuz",
    "uint16",
    "uint32",
    "uint64",
    "qint8",
    "quint8",
    "qint32",
    "quint4x2",
    "quint2x4",
];

fn supported_list() -> String {
    PtDtype::ALL.iter().map(|d| d.name()).collect::<Vec<_>>().join(", ")
}

fn refusal(cx: &Cx, module: &str, name: &str) -> LoadError {
    cx.err(
        format!(
            "refusing to load it: its pickle asks to call `{module}.{name}`, which could run code; only tensors, \
             dicts, lists and plain values are allowed"
        ),
        "convert it with a trusted Python (`torch.load(path, weights_only=True)`, then safetensors' `save_file`) \
         if you trust its origin",
    )
}
