//! Typed n-dimensional arrays and their wire form `{dtype, shape, data}`.
//!
//! On the wire an array is a MessagePack map with the dtype name, the shape and the row-major element
//! bytes in little-endian order, so Python decodes it with `numpy.frombuffer(data, dtype).reshape(shape)`
//! without copying.

use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::fmt;

/// Element type of an [`Array`], named as numpy names it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DType {
    Uint8,
    Float32,
    Float64,
}

impl DType {
    /// Bytes per element.
    pub fn item_size(self) -> usize {
        match self {
            DType::Uint8 => 1,
            DType::Float32 => 4,
            DType::Float64 => 8,
        }
    }

    /// The numpy name (`"uint8"`, `"float32"`, `"float64"`).
    pub fn name(self) -> &'static str {
        match self {
            DType::Uint8 => "uint8",
            DType::Float32 => "float32",
            DType::Float64 => "float64",
        }
    }
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// What one row of an observation key holds.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FieldSpec {
    pub dtype: DType,
    pub shape: Vec<usize>,
}

impl FieldSpec {
    /// Elements per row.
    pub fn row_len(&self) -> usize {
        self.shape.iter().product()
    }

    /// Observation fields in words: `state float32[35], rgb uint8[3, 84, 84]`.
    pub fn describe(fields: &std::collections::BTreeMap<String, FieldSpec>) -> String {
        let field = |(name, spec): (&String, &FieldSpec)| format!("{name} {spec}");
        fields.iter().map(field).collect::<Vec<_>>().join(", ")
    }
}

impl fmt::Display for FieldSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let shape: Vec<String> = self.shape.iter().map(usize::to_string).collect();
        write!(f, "{}[{}]", self.dtype, shape.join(", "))
    }
}

/// The elements of an [`Array`], one variant per [`DType`].
#[derive(Clone, Debug, PartialEq)]
pub enum ArrayData {
    Uint8(Vec<u8>),
    Float32(Vec<f32>),
    Float64(Vec<f64>),
}

impl ArrayData {
    pub fn dtype(&self) -> DType {
        match self {
            ArrayData::Uint8(_) => DType::Uint8,
            ArrayData::Float32(_) => DType::Float32,
            ArrayData::Float64(_) => DType::Float64,
        }
    }

    pub fn len(&self) -> usize {
        match self {
            ArrayData::Uint8(v) => v.len(),
            ArrayData::Float32(v) => v.len(),
            ArrayData::Float64(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A row-major n-dimensional array whose element count always matches its shape.
#[derive(Clone, Debug, PartialEq)]
pub struct Array {
    shape: Vec<usize>,
    data: ArrayData,
}

/// Why bytes or elements do not form an array.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ArrayError {
    #[error("shape {shape:?} holds {expected} elements but {actual} were given")]
    ShapeMismatch { shape: Vec<usize>, expected: usize, actual: usize },
    #[error("{dtype} data of {bytes} bytes is not a whole number of {item_size}-byte elements")]
    RaggedBytes { dtype: DType, bytes: usize, item_size: usize },
    #[error("shape {0:?} is too large")]
    TooLarge(Vec<usize>),
}

impl Array {
    /// An array of `data` with `shape`; errors when the element count differs from the shape's.
    pub fn new(shape: Vec<usize>, data: ArrayData) -> Result<Self, ArrayError> {
        let expected = element_count(&shape)?;
        if expected != data.len() {
            return Err(ArrayError::ShapeMismatch { shape, expected, actual: data.len() });
        }
        Ok(Self { shape, data })
    }

    /// A one-dimensional float32 array.
    pub fn from_f32(values: Vec<f32>) -> Self {
        Self { shape: vec![values.len()], data: ArrayData::Float32(values) }
    }

    /// A uint8 array of `shape`; errors when the length differs from the shape's.
    pub fn from_u8(shape: Vec<usize>, values: Vec<u8>) -> Result<Self, ArrayError> {
        Self::new(shape, ArrayData::Uint8(values))
    }

    /// Decodes little-endian element bytes of `dtype` into an array of `shape`.
    pub fn from_le_bytes(
        dtype: DType,
        shape: Vec<usize>,
        bytes: &[u8],
    ) -> Result<Self, ArrayError> {
        let item_size = dtype.item_size();
        if !bytes.len().is_multiple_of(item_size) {
            return Err(ArrayError::RaggedBytes { dtype, bytes: bytes.len(), item_size });
        }
        let expected = element_count(&shape)?;
        let actual = bytes.len() / item_size;
        if expected != actual {
            return Err(ArrayError::ShapeMismatch { shape, expected, actual });
        }
        let data = match dtype {
            DType::Uint8 => ArrayData::Uint8(bytes.to_vec()),
            DType::Float32 => ArrayData::Float32(
                bytes.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect(),
            ),
            DType::Float64 => ArrayData::Float64(
                bytes.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect(),
            ),
        };
        Ok(Self { shape, data })
    }

    /// The elements as little-endian bytes (the wire form).
    pub fn to_le_bytes(&self) -> Vec<u8> {
        match &self.data {
            ArrayData::Uint8(v) => v.clone(),
            ArrayData::Float32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ArrayData::Float64(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        }
    }

    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    pub fn dtype(&self) -> DType {
        self.data.dtype()
    }

    pub fn data(&self) -> &ArrayData {
        &self.data
    }

    pub fn len(&self) -> usize {
        self.data.len()
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// The elements if this is a float32 array.
    pub fn as_f32(&self) -> Option<&[f32]> {
        match &self.data {
            ArrayData::Float32(v) => Some(v),
            _ => None,
        }
    }

    /// The elements if this is a uint8 array.
    pub fn as_u8(&self) -> Option<&[u8]> {
        match &self.data {
            ArrayData::Uint8(v) => Some(v),
            _ => None,
        }
    }

    /// The elements converted to f32 (float64 is rounded; uint8 is widened).
    pub fn to_f32_vec(&self) -> Vec<f32> {
        match &self.data {
            ArrayData::Uint8(v) => v.iter().map(|&x| x as f32).collect(),
            ArrayData::Float32(v) => v.clone(),
            ArrayData::Float64(v) => v.iter().map(|&x| x as f32).collect(),
        }
    }
}

fn element_count(shape: &[usize]) -> Result<usize, ArrayError> {
    shape
        .iter()
        .try_fold(1usize, |n, &d| n.checked_mul(d))
        .ok_or_else(|| ArrayError::TooLarge(shape.to_vec()))
}

/// The wire form of an array.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct WireArray {
    dtype: DType,
    shape: Vec<usize>,
    #[serde(with = "serde_bytes")]
    data: Vec<u8>,
}

impl Serialize for Array {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        WireArray { dtype: self.dtype(), shape: self.shape.clone(), data: self.to_le_bytes() }
            .serialize(serializer)
    }
}

impl<'de> Deserialize<'de> for Array {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let wire = WireArray::deserialize(deserializer)?;
        Array::from_le_bytes(wire.dtype, wire.shape, &wire.data).map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn float32_round_trips_through_le_bytes() {
        let a = Array::new(vec![2, 2], ArrayData::Float32(vec![1.0, -2.5, f32::INFINITY, 0.0]))
            .unwrap();
        let b = Array::from_le_bytes(DType::Float32, vec![2, 2], &a.to_le_bytes()).unwrap();
        assert_eq!(a, b);
        assert_eq!(&a.to_le_bytes()[..4], &1.0f32.to_le_bytes());
    }

    #[test]
    fn shape_must_match_element_count() {
        let err = Array::new(vec![3], ArrayData::Float32(vec![1.0])).unwrap_err();
        assert_eq!(err, ArrayError::ShapeMismatch { shape: vec![3], expected: 3, actual: 1 });
        let err = Array::from_le_bytes(DType::Float32, vec![1], &[0, 0, 0]).unwrap_err();
        assert!(matches!(err, ArrayError::RaggedBytes { .. }), "{err}");
        let err = Array::from_le_bytes(DType::Uint8, vec![usize::MAX, 2], &[]).unwrap_err();
        assert!(matches!(err, ArrayError::TooLarge(_)), "{err}");
    }
}
