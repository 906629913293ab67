//! The realism mechanisms of the synthetic benchmark, each a switch of the generator.
//!
//! Every mechanism has a physical counterpart in the real datasets (README, "What makes the
//! environments differ"); `ccl generate --without M` switches one off, so the benchmark
//! ablation can measure how much of the domain gap each one accounts for. All are on by
//! default, and the protocol file records which were off.

use serde::{Deserialize, Serialize};
use std::collections::BTreeSet;

/// One realism mechanism.
#[derive(
    Clone,
    Copy,
    Debug,
    PartialEq,
    Eq,
    PartialOrd,
    Ord,
    Hash,
    Serialize,
    Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum Mechanism {
    /// Perceptual aliasing in each city's own way: terraced rows of one house type (Oxford), a
    /// grid of similar towers (DCC), long stretches of alike trees and embankments
    /// (Riverside), repeated campus blocks and houses (in-house).
    Aliasing,
    /// Facade relief: recessed windows (glass returns little), balconies, bay windows,
    /// awnings and door recesses.
    FacadeRelief,
    /// Irregular, partly see-through vegetation: multi-lobed crowns, hedges and bushes.
    Vegetation,
    /// Street furniture: signs, bins, bollards, shelters, benches.
    StreetFurniture,
    /// Moving vehicles in the other lane, different in every scan.
    Traffic,
    /// Sensor mounting: the ego vehicle's own occlusion and motion distortion within a sweep.
    Mounting,
    /// Each dataset's frame convention: PointNetVLAD submaps in a world-aligned frame, MulRan
    /// scans in the sensor frame at whatever heading the vehicle has.
    Frames,
    /// How far apart the traversals' dates are: Oxford's over a year (seasons, construction,
    /// roadworks), MulRan's a month, in-house's within one month.
    Dates,
    /// MulRan drives revisit places in the opposite direction too.
    Revisits,
}

impl Mechanism {
    pub const ALL: [Mechanism; 9] = [
        Mechanism::Aliasing,
        Mechanism::FacadeRelief,
        Mechanism::Vegetation,
        Mechanism::StreetFurniture,
        Mechanism::Traffic,
        Mechanism::Mounting,
        Mechanism::Frames,
        Mechanism::Dates,
        Mechanism::Revisits,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Mechanism::Aliasing => "aliasing",
            Mechanism::FacadeRelief => "facade-relief",
            Mechanism::Vegetation => "vegetation",
            Mechanism::StreetFurniture => "street-furniture",
            Mechanism::Traffic => "traffic",
            Mechanism::Mounting => "mounting",
            Mechanism::Frames => "frames",
            Mechanism::Dates => "dates",
            Mechanism::Revisits => "revisits",
        }
    }
}

/// Which mechanisms are on.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Realism {
    off: BTreeSet<Mechanism>,
}

impl Realism {
    /// Every mechanism on.
    pub fn full() -> Realism {
        Realism::default()
    }

    /// Every mechanism but `off`.
    pub fn without(off: &[Mechanism]) -> Realism {
        Realism {
            off: off.iter().copied().collect(),
        }
    }

    pub fn on(&self, m: Mechanism) -> bool {
        !self.off.contains(&m)
    }

    /// The mechanisms switched off, in a fixed order.
    pub fn off(&self) -> Vec<Mechanism> {
        self.off.iter().copied().collect()
    }
}
