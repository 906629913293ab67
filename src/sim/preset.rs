//! Sizes of the synthetic benchmark.
//!
//! `smoke` exists for tests (seconds), `demo` is the default and is sized so that a whole
//! ablation trains on two CPU cores in minutes, `full` follows the proportions of the paper's
//! datasets (tens of thousands of submaps; hours to generate, gigabytes on disk).

use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    Smoke,
    Demo,
    Full,
}

/// Sizes of an environment written in the PointNetVLAD layout.
#[derive(Clone, Debug)]
pub struct PnvSizes {
    pub world_m: [f32; 2],
    pub route_m: f32,
    pub runs: usize,
    /// Runs scored at test time (the first ones).
    pub test_runs: usize,
    pub region_half_m: f64,
    pub regions: usize,
    /// Runs held out for validation (per group that has training data).
    pub validation_runs: usize,
    /// Half size of the validation region (per group), kept apart from the test regions.
    pub validation_half_m: f64,
}

/// Sizes of an environment written in the MulRan layout.
#[derive(Clone, Debug)]
pub struct MulranSizes {
    pub world_m: [f32; 2],
    /// Length of the exploring part of each sequence's loop route: 01 (training), 02 and 03
    /// (test), 04 (validation).
    pub walk_m: [f32; 4],
    pub scan_spacing_m: f32,
}

#[derive(Clone, Debug)]
pub struct PresetSizes {
    pub oxford: PnvSizes,
    pub inhouse: PnvSizes,
    pub dcc: MulranSizes,
    pub riverside: MulranSizes,
    pub ouster_columns: usize,
    pub velodyne_columns: usize,
}

impl Preset {
    pub fn name(self) -> &'static str {
        match self {
            Preset::Smoke => "smoke",
            Preset::Demo => "demo",
            Preset::Full => "full",
        }
    }

    pub fn sizes(self) -> PresetSizes {
        match self {
            Preset::Smoke => PresetSizes {
                oxford: PnvSizes {
                    world_m: [500.0, 500.0],
                    route_m: 600.0,
                    runs: 2,
                    test_runs: 2,
                    region_half_m: 40.0,
                    regions: 1,
                    validation_runs: 2,
                    validation_half_m: 25.0,
                },
                inhouse: PnvSizes {
                    world_m: [300.0, 300.0],
                    route_m: 300.0,
                    runs: 2,
                    test_runs: 2,
                    region_half_m: 40.0,
                    regions: 1,
                    validation_runs: 2,
                    validation_half_m: 25.0,
                },
                dcc: MulranSizes {
                    world_m: [500.0, 500.0],
                    walk_m: [420.0, 760.0, 760.0, 760.0],
                    scan_spacing_m: 12.0,
                },
                riverside: MulranSizes {
                    world_m: [900.0, 500.0],
                    walk_m: [420.0, 760.0, 760.0, 760.0],
                    scan_spacing_m: 12.0,
                },
                ouster_columns: 256,
                velodyne_columns: 512,
            },
            Preset::Demo => PresetSizes {
                oxford: PnvSizes {
                    world_m: [900.0, 800.0],
                    route_m: 2000.0,
                    runs: 4,
                    test_runs: 4,
                    region_half_m: 100.0,
                    regions: 2,
                    validation_runs: 2,
                    validation_half_m: 80.0,
                },
                inhouse: PnvSizes {
                    world_m: [600.0, 600.0],
                    route_m: 1000.0,
                    runs: 3,
                    test_runs: 3,
                    region_half_m: 80.0,
                    regions: 1,
                    validation_runs: 2,
                    validation_half_m: 60.0,
                },
                dcc: MulranSizes {
                    world_m: [900.0, 900.0],
                    walk_m: [900.0, 700.0, 700.0, 600.0],
                    scan_spacing_m: 4.0,
                },
                riverside: MulranSizes {
                    world_m: [1800.0, 700.0],
                    walk_m: [900.0, 700.0, 700.0, 600.0],
                    scan_spacing_m: 4.0,
                },
                ouster_columns: 1024,
                velodyne_columns: 2083,
            },
            Preset::Full => PresetSizes {
                oxford: PnvSizes {
                    world_m: [2000.0, 1800.0],
                    route_m: 7000.0,
                    runs: 44,
                    test_runs: 23,
                    region_half_m: 150.0,
                    regions: 4,
                    validation_runs: 4,
                    validation_half_m: 150.0,
                },
                inhouse: PnvSizes {
                    world_m: [1400.0, 1400.0],
                    route_m: 2000.0,
                    runs: 5,
                    test_runs: 5,
                    region_half_m: 150.0,
                    regions: 3,
                    validation_runs: 2,
                    validation_half_m: 150.0,
                },
                dcc: MulranSizes {
                    world_m: [2500.0, 2500.0],
                    walk_m: [5000.0, 3500.0, 3500.0, 2000.0],
                    scan_spacing_m: 2.0,
                },
                riverside: MulranSizes {
                    world_m: [5000.0, 1200.0],
                    walk_m: [5000.0, 3500.0, 3500.0, 2000.0],
                    scan_spacing_m: 2.0,
                },
                ouster_columns: 1024,
                velodyne_columns: 2083,
            },
        }
    }
}
