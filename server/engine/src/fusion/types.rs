//! The vocabulary every fusion model shares: which model, which axis, a
//! value per axis, which sensors, and what can go wrong.

use serde::{Deserialize, Serialize};

/// Most sensors a calibration may have (the sensor mask is a `u16`).
pub const MAX_SENSORS: usize = 16;

/// Which fusion model.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FusionKind {
    Weighted,
    Townsend,
    Gain,
}

impl FusionKind {
    pub const ALL: [FusionKind; 3] = [FusionKind::Weighted, FusionKind::Townsend, FusionKind::Gain];

    pub fn name(self) -> &'static str {
        match self {
            FusionKind::Weighted => "weighted",
            FusionKind::Townsend => "townsend",
            FusionKind::Gain => "gain",
        }
    }

    pub fn parse(s: &str) -> Option<FusionKind> {
        Self::ALL.into_iter().find(|k| k.name() == s)
    }

    pub(super) fn index(self) -> usize {
        self as usize
    }
}

/// Pitch (0) or roll (1).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Axis {
    Pitch = 0,
    Roll = 1,
}

impl Axis {
    pub(crate) const BOTH: [Axis; 2] = [Axis::Pitch, Axis::Roll];
    pub(super) fn other(self) -> Axis {
        match self {
            Axis::Pitch => Axis::Roll,
            Axis::Roll => Axis::Pitch,
        }
    }
}

/// A value per axis.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PerAxis<T> {
    pub pitch: T,
    pub roll: T,
}

impl<T> PerAxis<T> {
    pub(crate) fn get(&self, axis: Axis) -> &T {
        match axis {
            Axis::Pitch => &self.pitch,
            Axis::Roll => &self.roll,
        }
    }
    pub(super) fn from_fn(mut f: impl FnMut(Axis) -> T) -> Self {
        PerAxis {
            pitch: f(Axis::Pitch),
            roll: f(Axis::Roll),
        }
    }
    pub(super) fn try_from_fn<E>(mut f: impl FnMut(Axis) -> Result<T, E>) -> Result<Self, E> {
        Ok(PerAxis {
            pitch: f(Axis::Pitch)?,
            roll: f(Axis::Roll)?,
        })
    }
}

/// Which sensors a frame used: bit k = sensor k.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct SensorMask(pub u16);

impl SensorMask {
    pub(crate) fn all(n: usize) -> Self {
        SensorMask(((1u32 << n) - 1) as u16)
    }
    pub(crate) fn contains(self, k: usize) -> bool {
        self.0 & (1 << k) != 0
    }
    pub(crate) fn is_empty(self) -> bool {
        self.0 == 0
    }
    pub fn indices(self) -> impl Iterator<Item = usize> {
        MaskIndices(self.0)
    }
}

/// The set bits of a mask, lowest first.
struct MaskIndices(u16);

impl Iterator for MaskIndices {
    type Item = usize;

    #[inline]
    fn next(&mut self) -> Option<usize> {
        if self.0 == 0 {
            return None;
        }
        let k = self.0.trailing_zeros() as usize;
        self.0 &= self.0 - 1;
        Some(k)
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FusionError {
    #[error("{0} sensors: at most {MAX_SENSORS} are supported")]
    TooManySensors(usize),
    #[error("no training row has every sensor present with a known reference")]
    NoRows,
    #[error("the weight problem did not converge (degenerate training data)")]
    QpDidNotConverge,
    #[error("the calibration's fusion parameters are inconsistent: {0}")]
    Inconsistent(String),
}
