//! The tensor element types a `.pt` file can hold and this reader supports, with the names
//! PyTorch gives them (`torch.float32`) and the legacy storage classes that a pickle's persistent
//! ids name (`torch.FloatStorage`). Shared by the pickle machine, which resolves those names, and
//! the archive API, which reports dtypes.

/// A tensor element type that `.pt` files can hold and this reader supports.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PtDtype {
    F64,
    F32,
    F16,
    BF16,
    I64,
    I32,
    I16,
    I8,
    U8,
    Bool,
}

impl PtDtype {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            PtDtype::F64 | PtDtype::I64 => 8,
            PtDtype::F32 | PtDtype::I32 => 4,
            PtDtype::F16 | PtDtype::BF16 | PtDtype::I16 => 2,
            PtDtype::I8 | PtDtype::U8 | PtDtype::Bool => 1,
        }
    }

    /// PyTorch's name for it (`torch.<name>`).
    pub fn name(self) -> &'static str {
        match self {
            PtDtype::F64 => "float64",
            PtDtype::F32 => "float32",
            PtDtype::F16 => "float16",
            PtDtype::BF16 => "bfloat16",
            PtDtype::I64 => "int64",
            PtDtype::I32 => "int32",
            PtDtype::I16 => "int16",
            PtDtype::I8 => "int8",
            PtDtype::U8 => "uint8",
            PtDtype::Bool => "bool",
        }
    }

    pub(super) const ALL: [PtDtype; 10] = [
        PtDtype::F64,
        PtDtype::F32,
        PtDtype::F16,
        PtDtype::BF16,
        PtDtype::I64,
        PtDtype::I32,
        PtDtype::I16,
        PtDtype::I8,
        PtDtype::U8,
        PtDtype::Bool,
    ];

    /// The legacy typed-storage class that persistent ids name, e.g. `FloatStorage`.
    pub(super) fn storage_name(self) -> &'static str {
        match self {
            PtDtype::F64 => "DoubleStorage",
            PtDtype::F32 => "FloatStorage",
            PtDtype::F16 => "HalfStorage",
            PtDtype::BF16 => "BFloat16Storage",
            PtDtype::I64 => "LongStorage",
            PtDtype::I32 => "IntStorage",
            PtDtype::I16 => "ShortStorage",
            PtDtype::I8 => "CharStorage",
            PtDtype::U8 => "ByteStorage",
            PtDtype::Bool => "BoolStorage",
        }
    }
}
