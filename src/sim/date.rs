//! The dates of the traversals, and what changes between them.
//!
//! The real datasets differ in how far apart their traversals are: Oxford's runs span a year
//! (bare trees in winter, scaffolding, roadworks, rebuilt houses), MulRan's sequences a month,
//! the in-house runs a few days. With the dates mechanism on, each environment follows its
//! dataset's calendar; without it every traversal draws the same moderate changes.

use super::vegetation::Foliage;
use crate::rng::{label, stream};
use rand::Rng;

/// How far apart an environment's traversals are.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Calendar {
    /// Spread over a year (Oxford RobotCar, May 2014 to late 2015).
    Year,
    /// Within about a month, in one season (MulRan).
    Month,
    /// Within a few days (the PointNetVLAD in-house data).
    Days,
    /// Every traversal draws moderate random changes (the dates mechanism off).
    Unordered,
}

/// How a town looks on the date of one traversal.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Date {
    /// Seed of this date's changes.
    pub seed: u64,
    /// Day of the year (0 = 1 January), for naming runs.
    pub day: u32,
    pub foliage: Foliage,
    /// Probability that a parking slot is occupied by a passing car.
    pub parking: f32,
    /// Probability that a parking slot looks as it usually does (its resident car, or empty).
    pub persistence: f32,
    /// Probability that a building was rebuilt (height changed) or demolished.
    pub rebuilt: f32,
    /// Probability that a building's front is behind scaffolding.
    pub construction: f32,
    /// Probability that a street has roadworks (barriers and cones along a lane).
    pub roadworks: f32,
}

/// Foliage on day `day` of the year: bare and see-through in winter, full in summer.
fn season(day: u32) -> Foliage {
    match day {
        0..=89 | 335.. => Foliage {
            size: 0.75,
            porosity: 0.85,
        },
        90..=150 => Foliage {
            size: 0.9,
            porosity: 0.4,
        },
        151..=272 => Foliage {
            size: 1.0,
            porosity: 0.25,
        },
        _ => Foliage {
            size: 0.85,
            porosity: 0.55,
        },
    }
}

impl Date {
    /// The date of traversal `run` of `runs` of environment `env` under `calendar`; the first
    /// traversal is the reference (nothing rebuilt).
    pub fn of(
        seed: u64,
        env: &str,
        run: usize,
        runs: usize,
        calendar: Calendar,
        parking: f32,
    ) -> Date {
        let mut r = stream(seed, &[label(env), label("date"), run as u64]);
        let first = run == 0;
        let occupied = (parking * r.gen_range(0.6..1.3)).min(1.0);
        let mut date = Date {
            seed: r.gen(),
            day: 0,
            foliage: Foliage {
                size: 1.0,
                porosity: 0.3,
            },
            parking: occupied,
            persistence: 0.0,
            rebuilt: 0.0,
            construction: 0.0,
            roadworks: 0.0,
        };
        match calendar {
            Calendar::Year => {
                let spread = 365.0 * run as f32 / runs.max(1) as f32;
                date.day = (120.0 + spread + r.gen_range(0.0..20.0)) as u32 % 365;
                date.foliage = season(date.day);
                if !first {
                    date.rebuilt = 0.04;
                    date.construction = 0.06;
                    date.roadworks = 0.05;
                }
            }
            Calendar::Month => {
                date.day = 210 + (run as u32 * 10 + r.gen_range(0..5)) % 40;
                date.persistence = 0.5;
                date.foliage = Foliage {
                    size: r.gen_range(0.95..1.0),
                    porosity: r.gen_range(0.25..0.35),
                };
                if !first {
                    date.rebuilt = 0.01;
                    date.construction = 0.01;
                    date.roadworks = 0.01;
                }
            }
            Calendar::Days => {
                date.day = 160 + run as u32 % 10;
                date.persistence = 0.85;
                date.foliage = Foliage {
                    size: r.gen_range(0.98..1.0),
                    porosity: 0.3,
                };
            }
            Calendar::Unordered => {
                date.day = (run as u32 * 3) % 365;
                date.foliage = Foliage {
                    size: r.gen_range(0.7..1.1),
                    porosity: r.gen_range(0.2..0.6),
                };
                if !first {
                    date.rebuilt = 0.06;
                }
            }
        }
        date
    }
}
