//! Typed, flat per-episode columns: what a source hands to the store writer.
//!
//! A source reads one episode into an [`EpisodeData`]: one [`Values`] per feature, row-major,
//! `len * feature.elements()` elements. Keeping the element type in the enum (instead of raw bytes)
//! lets the writer hand the vectors to Arrow without copying or alignment games.

use std::sync::Arc;

use arrow_array::{
    types, ArrayRef, BooleanArray, FixedSizeBinaryArray, FixedSizeListArray, PrimitiveArray,
};
use arrow_buffer::{Buffer, ScalarBuffer};
use arrow_schema::Field;

use crate::feature::{DType, Feature};
use crate::{Error, Result};

/// A flat vector of one dtype.
#[derive(Clone, Debug, PartialEq)]
#[allow(missing_docs)]
pub enum Values {
    Bool(Vec<bool>),
    Uint8(Vec<u8>),
    Int8(Vec<i8>),
    Uint16(Vec<u16>),
    Int16(Vec<i16>),
    Uint32(Vec<u32>),
    Int32(Vec<i32>),
    Uint64(Vec<u64>),
    Int64(Vec<i64>),
    Float32(Vec<f32>),
    Float64(Vec<f64>),
}

/// Runs `$body` with `$v` bound to the inner `Vec` of any [`Values`] variant.
#[macro_export]
macro_rules! with_values {
    ($values:expr, $v:ident => $body:expr) => {
        match $values {
            $crate::Values::Bool($v) => $body,
            $crate::Values::Uint8($v) => $body,
            $crate::Values::Int8($v) => $body,
            $crate::Values::Uint16($v) => $body,
            $crate::Values::Int16($v) => $body,
            $crate::Values::Uint32($v) => $body,
            $crate::Values::Int32($v) => $body,
            $crate::Values::Uint64($v) => $body,
            $crate::Values::Int64($v) => $body,
            $crate::Values::Float32($v) => $body,
            $crate::Values::Float64($v) => $body,
        }
    };
}

impl Values {
    /// The dtype of the elements.
    pub fn dtype(&self) -> DType {
        match self {
            Values::Bool(_) => DType::Bool,
            Values::Uint8(_) => DType::Uint8,
            Values::Int8(_) => DType::Int8,
            Values::Uint16(_) => DType::Uint16,
            Values::Int16(_) => DType::Int16,
            Values::Uint32(_) => DType::Uint32,
            Values::Int32(_) => DType::Int32,
            Values::Uint64(_) => DType::Uint64,
            Values::Int64(_) => DType::Int64,
            Values::Float32(_) => DType::Float32,
            Values::Float64(_) => DType::Float64,
        }
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        with_values!(self, v => v.len())
    }

    /// True when there are no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Element `i` as `f64` (bools as 0/1). Used for statistics.
    pub fn get_f64(&self, i: usize) -> f64 {
        match self {
            Values::Bool(v) => v[i] as u8 as f64,
            Values::Uint8(v) => v[i] as f64,
            Values::Int8(v) => v[i] as f64,
            Values::Uint16(v) => v[i] as f64,
            Values::Int16(v) => v[i] as f64,
            Values::Uint32(v) => v[i] as f64,
            Values::Int32(v) => v[i] as f64,
            Values::Uint64(v) => v[i] as f64,
            Values::Int64(v) => v[i] as f64,
            Values::Float32(v) => v[i] as f64,
            Values::Float64(v) => v[i],
        }
    }

    /// Appends every element converted to `f32` (bools as 0/1): how numeric columns become model
    /// inputs (sampler batches, encoder low-dim inputs).
    pub fn extend_f32(&self, out: &mut Vec<f32>) {
        match self {
            Values::Bool(x) => out.extend(x.iter().map(|&b| b as u8 as f32)),
            Values::Float32(x) => out.extend_from_slice(x),
            Values::Float64(x) => out.extend(x.iter().map(|&y| y as f32)),
            other => out.extend((0..other.len()).map(|i| other.get_f64(i) as f32)),
        }
    }

    /// Index of the first NaN or infinite element, if any (always `None` for integers).
    pub fn first_nonfinite(&self) -> Option<usize> {
        match self {
            Values::Float32(v) => v.iter().position(|x| !x.is_finite()),
            Values::Float64(v) => v.iter().position(|x| !x.is_finite()),
            _ => None,
        }
    }

    /// Converts into the Arrow array for `feature` (see [`crate::feature`]); no copy of the data.
    pub fn into_arrow(self, feature: &Feature) -> Result<ArrayRef> {
        let per_frame = feature.elements();
        if self.dtype() != feature.dtype {
            return Err(Error::Schema(format!(
                "feature {:?}: values are {}, the feature is {}",
                feature.name,
                self.dtype(),
                feature.dtype
            )));
        }
        if per_frame == 0 || !self.len().is_multiple_of(per_frame) {
            return Err(Error::Schema(format!(
                "feature {:?}: {} values do not divide into frames of {} elements",
                feature.name,
                self.len(),
                per_frame
            )));
        }
        if feature.is_image() {
            let Values::Uint8(v) = self else {
                unreachable!("checked dtype")
            };
            let arr = FixedSizeBinaryArray::try_new(per_frame as i32, Buffer::from_vec(v), None)?;
            return Ok(Arc::new(arr));
        }
        let flat: ArrayRef = match self {
            Values::Bool(v) => Arc::new(BooleanArray::from(v)),
            Values::Uint8(v) => prim::<types::UInt8Type>(v),
            Values::Int8(v) => prim::<types::Int8Type>(v),
            Values::Uint16(v) => prim::<types::UInt16Type>(v),
            Values::Int16(v) => prim::<types::Int16Type>(v),
            Values::Uint32(v) => prim::<types::UInt32Type>(v),
            Values::Int32(v) => prim::<types::Int32Type>(v),
            Values::Uint64(v) => prim::<types::UInt64Type>(v),
            Values::Int64(v) => prim::<types::Int64Type>(v),
            Values::Float32(v) => prim::<types::Float32Type>(v),
            Values::Float64(v) => prim::<types::Float64Type>(v),
        };
        if feature.shape.is_empty() {
            return Ok(flat);
        }
        let item = Arc::new(Field::new("item", feature.dtype.arrow(), false));
        Ok(Arc::new(FixedSizeListArray::try_new(
            item,
            per_frame as i32,
            flat,
            None,
        )?))
    }
}

fn prim<T: arrow_array::ArrowPrimitiveType>(v: Vec<T::Native>) -> ArrayRef {
    Arc::new(PrimitiveArray::<T>::new(ScalarBuffer::from(v), None))
}

/// One episode's frames, as a source produced them.
#[derive(Clone, Debug)]
pub struct EpisodeData {
    /// Frames in the episode.
    pub len: usize,
    /// One column per store feature, in the manifest's feature order.
    pub columns: Vec<Values>,
    /// Per-frame timestamps in seconds, when the source knows them.
    pub timestamps: Option<Vec<f64>>,
}
