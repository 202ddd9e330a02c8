//! Observation and action spaces, as gymnasium defines them: `Box` and `Dict`.

use crate::array::{Array, DType};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// A space of arrays or of named sub-spaces.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "lowercase", deny_unknown_fields)]
pub enum Space {
    Box(BoxSpace),
    Dict(DictSpace),
}

/// A box in R^n (or in the integers, for uint8): per-element bounds `low <= x <= high`.
///
/// `low` and `high` hold either one bound per element (row-major) or one bound for all elements.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoxSpace {
    pub dtype: DType,
    pub shape: Vec<usize>,
    pub low: Vec<f64>,
    pub high: Vec<f64>,
}

/// Named sub-spaces; observations of a Dict space carry one array per name.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DictSpace {
    pub spaces: BTreeMap<String, Space>,
}

impl BoxSpace {
    /// A box whose every element lies in `[low, high]`.
    pub fn uniform(dtype: DType, shape: Vec<usize>, low: f64, high: f64) -> Self {
        Self { dtype, shape, low: vec![low], high: vec![high] }
    }

    /// Number of elements of a member of this space.
    pub fn element_count(&self) -> usize {
        self.shape.iter().product()
    }

    /// The bounds of element `i`.
    pub fn bounds(&self, i: usize) -> (f64, f64) {
        let pick = |v: &[f64]| if v.len() == 1 { v[0] } else { v[i] };
        (pick(&self.low), pick(&self.high))
    }

    /// Whether `array` has this space's dtype and shape and lies within its bounds.
    pub fn contains(&self, array: &Array) -> bool {
        if array.dtype() != self.dtype || array.shape() != self.shape.as_slice() {
            return false;
        }
        array.to_f32_vec().iter().enumerate().all(|(i, &x)| {
            let (lo, hi) = self.bounds(i);
            (x as f64) >= lo && (x as f64) <= hi
        })
    }
}

impl Space {
    /// The space as a box, if it is one.
    pub fn as_box(&self) -> Option<&BoxSpace> {
        match self {
            Space::Box(b) => Some(b),
            Space::Dict(_) => None,
        }
    }
}
