//! Features: the typed columns of a store, and how each maps onto Arrow.
//!
//! A feature keeps the dtype it had in the source (a robomimic `float64` action stays `float64`),
//! because silently narrowing to `f32` would make round trips lossy. The mapping onto Arrow is
//! fixed and documented in `docs/store-format.md`:
//!
//! | shape        | kind    | Arrow type                                   |
//! |--------------|---------|----------------------------------------------|
//! | `[]`         | any     | the primitive (`Boolean` for `bool`)         |
//! | `[H, W, C]`  | `image` | `FixedSizeBinary(H*W*C)`: raw uint8 HWC      |
//! | anything else| any     | `FixedSizeList<primitive, prod(shape)>`      |
//!
//! Images are `FixedSizeBinary` rather than a list of `uint8` because Parquet stores a list value
//! by value with repetition levels (tens of thousands per frame), whereas a fixed-size binary is one
//! contiguous byte run per frame: it writes and reads at memcpy speed and any Arrow reader can view
//! it as `uint8[H, W, C]` without copying.

use std::collections::HashMap;
use std::fmt;
use std::sync::Arc;

use arrow_schema::{DataType, Field};
use serde::{Deserialize, Serialize};

/// Field-metadata key holding a feature's shape as JSON, e.g. `[84,84,3]`.
pub const FIELD_META_SHAPE: &str = "ptpdata.shape";
/// Field-metadata key holding a feature's kind.
pub const FIELD_META_KIND: &str = "ptpdata.kind";
/// Field-metadata key holding a feature's element dtype.
pub const FIELD_META_DTYPE: &str = "ptpdata.dtype";

/// Why `name` cannot name a feature, a camera or a dataset, or `None` when it can.
///
/// Names end up in file and folder names (an export's `videos/<camera>/…`, a dataset folder), so
/// one rule holds for every source: no path separator (`/`, `\`), no `..`, no control character
/// (NUL included), no leading `.` (hidden files, `.` and `..`), not empty, at most 255 bytes.
/// Checked at ingest for every source and again at every export, for stores written before the
/// check existed.
pub fn name_problem(name: &str) -> Option<&'static str> {
    if name.is_empty() {
        Some("it is empty")
    } else if name.len() > 255 {
        Some("it is longer than 255 bytes")
    } else if name.contains(['/', '\\']) {
        Some("it contains a path separator")
    } else if name.contains("..") {
        Some("it contains '..'")
    } else if name.chars().any(char::is_control) {
        Some("it contains a control character")
    } else if name.starts_with('.') {
        Some("it starts with '.'")
    } else {
        None
    }
}

/// [`name_problem`] as an error: `what` says what the name names (`feature`, `dataset name`).
pub fn check_name(what: &str, name: &str) -> crate::Result<()> {
    match name_problem(name) {
        None => Ok(()),
        Some(why) => Err(crate::Error::BadName {
            what: what.to_string(),
            name: name.to_string(),
            why,
        }),
    }
}

/// Element type of a feature, named as numpy names it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
#[allow(missing_docs)]
pub enum DType {
    Bool,
    Uint8,
    Int8,
    Uint16,
    Int16,
    Uint32,
    Int32,
    Uint64,
    Int64,
    Float32,
    Float64,
}

impl DType {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::Bool | DType::Uint8 | DType::Int8 => 1,
            DType::Uint16 | DType::Int16 => 2,
            DType::Uint32 | DType::Int32 | DType::Float32 => 4,
            DType::Uint64 | DType::Int64 | DType::Float64 => 8,
        }
    }

    /// True for `float32` and `float64`.
    pub fn is_float(self) -> bool {
        matches!(self, DType::Float32 | DType::Float64)
    }

    /// The numpy-style name (`"float32"`).
    pub fn name(self) -> &'static str {
        match self {
            DType::Bool => "bool",
            DType::Uint8 => "uint8",
            DType::Int8 => "int8",
            DType::Uint16 => "uint16",
            DType::Int16 => "int16",
            DType::Uint32 => "uint32",
            DType::Int32 => "int32",
            DType::Uint64 => "uint64",
            DType::Int64 => "int64",
            DType::Float32 => "float32",
            DType::Float64 => "float64",
        }
    }

    /// The Arrow primitive type of one element.
    pub fn arrow(self) -> DataType {
        match self {
            DType::Bool => DataType::Boolean,
            DType::Uint8 => DataType::UInt8,
            DType::Int8 => DataType::Int8,
            DType::Uint16 => DataType::UInt16,
            DType::Int16 => DataType::Int16,
            DType::Uint32 => DataType::UInt32,
            DType::Int32 => DataType::Int32,
            DType::Uint64 => DataType::UInt64,
            DType::Int64 => DataType::Int64,
            DType::Float32 => DataType::Float32,
            DType::Float64 => DataType::Float64,
        }
    }
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// What a feature means to a policy; decides defaults downstream (the sampler's action key, the
/// encoder's image keys) and how statistics are computed (images per channel in `[0, 1]`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
#[allow(missing_docs)]
pub enum FeatureKind {
    Action,
    State,
    Image,
    Reward,
    Other,
}

impl fmt::Display for FeatureKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            FeatureKind::Action => "action",
            FeatureKind::State => "state",
            FeatureKind::Image => "image",
            FeatureKind::Reward => "reward",
            FeatureKind::Other => "other",
        })
    }
}

/// A feature's name without its observation prefix and image suffix (`obs.agentview_image` →
/// `agentview`, `observation.images.top` → `top`, `observation.eef_pos` → `eef_pos`): a camera's
/// name in LeRobot's `observation.images.<camera>`, an element's name in `observation.state`.
pub fn short_name(name: &str) -> &str {
    let n = ["observation.images.", "observation.", "obs."]
        .iter()
        .find_map(|p| name.strip_prefix(p))
        .unwrap_or(name);
    n.strip_suffix("_image").unwrap_or(n)
}

/// One per-frame column of the store.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Feature {
    /// Column name, e.g. `obs.agentview_image` or `actions`.
    pub name: String,
    /// Element dtype, as in the source.
    pub dtype: DType,
    /// Per-frame shape (`[]` for a scalar, `[7]` for a vector, `[H, W, C]` for an image).
    pub shape: Vec<usize>,
    /// Meaning.
    pub kind: FeatureKind,
}

impl Feature {
    /// Elements per frame.
    pub fn elements(&self) -> usize {
        self.shape.iter().product()
    }

    /// Bytes per frame.
    pub fn frame_bytes(&self) -> usize {
        self.elements() * self.dtype.size()
    }

    /// True when the feature is stored as a raw HWC image (`FixedSizeBinary`).
    pub fn is_image(&self) -> bool {
        self.kind == FeatureKind::Image && self.dtype == DType::Uint8 && self.shape.len() == 3
    }

    /// True for a simulator's full state recorded beside the observations — robomimic's
    /// `states` (every MuJoCo `qpos`/`qvel`, the object's included) and its `next_obs.*` copies.
    /// Privileged information no Diffusion Policy, robomimic or LeRobot config observes, so no
    /// default puts it into a policy's observation (name it to get it).
    pub fn is_simulator_state(&self) -> bool {
        self.name == "states" || self.name.starts_with("next_obs.")
    }

    /// True for what a policy observes when none are named (`ptpdata sample`, the Python
    /// `Windows`): a low-dim state feature that is not a simulator's state.
    pub fn observed_by_default(&self) -> bool {
        self.kind == FeatureKind::State && !self.is_image() && !self.is_simulator_state()
    }

    /// True for the features LeRobot's names concatenate into `observation.state` (float32, in
    /// store order): the default observations that are numbers (boolean flags keep their name).
    pub fn in_lerobot_state(&self) -> bool {
        self.observed_by_default() && self.dtype != DType::Bool
    }

    /// Names of this feature's elements where they are concatenated with others (LeRobot's
    /// `observation.state`): the short name for a scalar, `<short>_<j>` for element `j`.
    pub fn element_names(&self) -> Vec<String> {
        let (short, n) = (short_name(&self.name), self.elements());
        if n == 1 {
            return vec![short.to_string()];
        }
        (0..n).map(|j| format!("{short}_{j}")).collect()
    }

    /// The Arrow type of this feature's column (see the module docs).
    pub fn arrow_type(&self) -> DataType {
        if self.is_image() {
            DataType::FixedSizeBinary(self.elements() as i32)
        } else if self.shape.is_empty() {
            self.dtype.arrow()
        } else {
            DataType::FixedSizeList(
                Arc::new(Field::new("item", self.dtype.arrow(), false)),
                self.elements() as i32,
            )
        }
    }

    /// The Arrow field, carrying shape, kind and dtype in its metadata.
    pub fn arrow_field(&self) -> Field {
        let meta = HashMap::from([
            (
                FIELD_META_SHAPE.to_string(),
                serde_json::to_string(&self.shape).expect("shape serializes"),
            ),
            (FIELD_META_KIND.to_string(), self.kind.to_string()),
            (FIELD_META_DTYPE.to_string(), self.dtype.name().to_string()),
        ]);
        Field::new(&self.name, self.arrow_type(), false).with_metadata(meta)
    }
}

#[cfg(test)]
mod name_tests {
    use super::{name_problem, short_name, DType, Feature, FeatureKind};

    #[test]
    fn names_that_could_leave_a_folder_are_refused() {
        for ok in [
            "observation.images.top",
            "obs.agentview_image",
            "action",
            "a.b",
            "x-y_z 1",
        ] {
            assert_eq!(name_problem(ok), None, "{ok:?}");
        }
        for bad in [
            "",
            "../../../x",
            "..",
            ".",
            ".hidden",
            "a/b",
            "a\\b",
            "a..b",
            "nul\0byte",
            "new\nline",
            &"x".repeat(256),
        ] {
            assert!(name_problem(bad).is_some(), "{bad:?} should be refused");
        }
    }

    #[test]
    fn simulator_state_is_not_observed_by_default_and_flags_stay_out_of_lerobots_state() {
        let f = |name: &str, dtype, shape: Vec<usize>, kind| Feature {
            name: name.into(),
            dtype,
            shape,
            kind,
        };
        let states = f("states", DType::Float64, vec![45], FeatureKind::State);
        let next = f(
            "next_obs.object",
            DType::Float64,
            vec![10],
            FeatureKind::State,
        );
        let eef = f(
            "obs.robot0_eef_pos",
            DType::Float32,
            vec![3],
            FeatureKind::State,
        );
        let zarr = f("state", DType::Float32, vec![5], FeatureKind::State);
        let flag = f("obs.flag", DType::Bool, vec![], FeatureKind::State);
        let cam = f(
            "obs.agentview_image",
            DType::Uint8,
            vec![8, 8, 3],
            FeatureKind::Image,
        );
        assert!(states.is_simulator_state() && !states.observed_by_default());
        assert!(!next.observed_by_default());
        assert!(eef.observed_by_default() && eef.in_lerobot_state());
        assert!(zarr.observed_by_default() && zarr.in_lerobot_state());
        assert!(flag.observed_by_default() && !flag.in_lerobot_state());
        assert!(!cam.observed_by_default());
        assert_eq!(short_name(&cam.name), "agentview");
        assert_eq!(short_name("observation.images.top"), "top");
        assert_eq!(
            eef.element_names(),
            ["robot0_eef_pos_0", "robot0_eef_pos_1", "robot0_eef_pos_2"]
        );
        assert_eq!(flag.element_names(), ["flag"]);
    }
}
