//! Simulated LiDARs: ray patterns, range noise, dropout and intensity.
//!
//! Three sensor models stand in for the sensors of the real datasets: a SICK LMS-151 in
//! push-broom configuration (Oxford RobotCar), an Ouster OS1-64 (MulRan) and a Velodyne
//! HDL-64E (the PointNetVLAD in-house data). A sensor turns a pose into a set of rays; casting
//! them against a [`World`] gives points in the sensor frame.

use super::world::{normalize, Object, World, V3};
use rand::Rng;
use rand_distr::{Distribution, Normal};

/// Pose of a sensor: position and heading (yaw about +z), level with the world.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SensorPose {
    pub position: V3,
    pub yaw: f32,
}

impl SensorPose {
    /// Rotates a sensor-frame direction into the world frame.
    pub fn rotate(&self, v: V3) -> V3 {
        let (c, s) = (self.yaw.cos(), self.yaw.sin());
        [c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]]
    }

    pub fn to_world(&self, v: V3) -> V3 {
        let r = self.rotate(v);
        [
            r[0] + self.position[0],
            r[1] + self.position[1],
            r[2] + self.position[2],
        ]
    }

    /// The pose a fraction `f` of the way to `other` (position and heading interpolated).
    pub fn towards(&self, other: &SensorPose, f: f32) -> SensorPose {
        let lerp = |a: f32, b: f32| a + (b - a) * f;
        let mut dyaw = other.yaw - self.yaw;
        dyaw -= std::f32::consts::TAU * (dyaw / std::f32::consts::TAU).round();
        SensorPose {
            position: [
                lerp(self.position[0], other.position[0]),
                lerp(self.position[1], other.position[1]),
                lerp(self.position[2], other.position[2]),
            ],
            yaw: self.yaw + dyaw * f,
        }
    }

    pub fn to_local(&self, w: V3) -> V3 {
        let d = [
            w[0] - self.position[0],
            w[1] - self.position[1],
            w[2] - self.position[2],
        ];
        let (c, s) = (self.yaw.cos(), self.yaw.sin());
        [c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]]
    }
}

/// A LiDAR model: the beam directions of one sweep and the physics of a return.
#[derive(Clone, Debug)]
pub struct Lidar {
    pub name: &'static str,
    /// Unit beam directions in the sensor frame (x forward, y left, z up).
    pub beams: Vec<V3>,
    pub min_range: f32,
    pub max_range: f32,
    /// Height of the sensor above the road.
    pub mount_height: f32,
    pub range_noise: f32,
    /// Probability of losing any return.
    pub dropout: f32,
    /// Beams per firing column of a spinning sensor (columns fire in turn over one sweep).
    pub beams_per_column: usize,
    /// Beams that hit the ego vehicle's own body (no return), when mounted on one.
    pub blocked: Vec<bool>,
}

/// Probability that a window pane returns nothing (the beam passes into the building or
/// reflects away): what makes glass facades full of holes in real scans.
const GLASS_LOSS: f32 = 0.7;

impl Lidar {
    /// Ouster OS1-64: 64 beams uniformly over ±16.6°, `columns` azimuth steps, ~120 m.
    pub fn ouster_os1_64(columns: usize) -> Lidar {
        let elevations: Vec<f32> = (0..64)
            .map(|i| (-16.6 + 33.2 * i as f32 / 63.0).to_radians())
            .collect();
        Lidar {
            name: "Ouster OS1-64",
            beams: spinning(&elevations, columns),
            min_range: 0.3,
            max_range: 120.0,
            mount_height: 1.9,
            range_noise: 0.03,
            dropout: 0.03,
            beams_per_column: 64,
            blocked: vec![],
        }
    }

    /// Velodyne HDL-64E: upper block of 32 lasers from +2° to −8.33°, lower block of 32 from
    /// −8.83° to −24.9°, about 2083 columns at 10 Hz, roof-mounted at 1.73 m.
    pub fn velodyne_hdl64e(columns: usize) -> Lidar {
        let mut elevations: Vec<f32> = (0..32)
            .map(|i| 2.0 - (2.0 + 8.33) * i as f32 / 31.0)
            .collect();
        elevations.extend((0..32).map(|i| -8.83 - (24.9 - 8.83) * i as f32 / 31.0));
        let elevations: Vec<f32> = elevations.into_iter().map(f32::to_radians).collect();
        Lidar {
            name: "Velodyne HDL-64E",
            beams: spinning(&elevations, columns),
            min_range: 0.9,
            max_range: 120.0,
            mount_height: 1.73,
            range_noise: 0.02,
            dropout: 0.02,
            beams_per_column: 64,
            blocked: vec![],
        }
    }

    /// SICK LMS-151 as a push-broom: one scan plane spanned by the lateral axis and the vertical
    /// tilted `tilt_deg` forward, 270° in 0.5° steps (541 rays), 50 m.
    pub fn sick_lms151_pushbroom(tilt_deg: f32) -> Lidar {
        let t = tilt_deg.to_radians();
        let up = [t.sin(), 0.0, t.cos()];
        let left = [0.0, 1.0, 0.0];
        let beams = (0..541)
            .map(|i| {
                let a = (-135.0 + 0.5 * i as f32).to_radians();
                normalize([
                    a.cos() * up[0] + a.sin() * left[0],
                    a.cos() * up[1] + a.sin() * left[1],
                    a.cos() * up[2] + a.sin() * left[2],
                ])
            })
            .collect();
        Lidar {
            name: "SICK LMS-151 (push-broom)",
            beams,
            min_range: 0.5,
            max_range: 50.0,
            mount_height: 2.2,
            range_noise: 0.015,
            dropout: 0.01,
            beams_per_column: 541,
            blocked: vec![],
        }
    }

    /// The sensor on a car roof: beams that would hit the car's body (a box `front` metres
    /// ahead of the sensor, `back` behind, `half_width` to each side, its roof `roof` metres
    /// below the sensor) return nothing.
    pub fn on_roof(mut self, front: f32, back: f32, half_width: f32, roof: f32) -> Lidar {
        self.blocked = self
            .beams
            .iter()
            .map(|d| {
                if d[2] >= 0.0 {
                    return false;
                }
                // Where the beam crosses the roof's height, is it above the car?
                let t = roof / -d[2];
                let (x, y) = (d[0] * t, d[1] * t);
                x < front && x > -back && y.abs() < half_width
            })
            .collect();
        self
    }

    /// Firing columns per sweep.
    pub fn columns(&self) -> usize {
        self.beams.len() / self.beams_per_column.max(1)
    }

    pub fn rays_per_sweep(&self) -> usize {
        self.beams.len()
    }

    /// One sweep from `pose`: points (x, y, z, intensity) in the sensor frame.
    pub fn sweep(&self, world: &World, pose: &SensorPose, rng: &mut impl Rng) -> Vec<[f32; 4]> {
        self.sweep_moving(world, &[], pose, pose, rng)
    }

    /// One sweep whose columns fire in turn while the sensor moves from `start` to `end`,
    /// among the transient objects `extra`. Each point is reported in the sensor frame of its
    /// own firing time, as a real sensor reports a raw, uncorrected scan.
    pub fn sweep_moving(
        &self,
        world: &World,
        extra: &[Object],
        start: &SensorPose,
        end: &SensorPose,
        rng: &mut impl Rng,
    ) -> Vec<[f32; 4]> {
        let noise = Normal::new(0.0f32, self.range_noise).unwrap();
        let mut out = Vec::with_capacity(self.beams.len() / 2);
        let columns = self.columns().max(1);
        let moving = start != end;
        let mut pose = *start;
        for (i, &beam) in self.beams.iter().enumerate() {
            if self.blocked.get(i).copied().unwrap_or(false) {
                continue;
            }
            let column = i / self.beams_per_column.max(1);
            if moving && i % self.beams_per_column.max(1) == 0 {
                pose = start.towards(end, column as f32 / columns as f32);
            }
            let d = pose.rotate(beam);
            let mut pass = |porosity: f32| rng.gen::<f32>() < porosity;
            let Some(hit) = world.cast(pose.position, d, self.max_range, extra, &mut pass) else {
                continue;
            };
            if hit.t < self.min_range || (hit.glass && rng.gen::<f32>() < GLASS_LOSS) {
                continue;
            }
            let cos = -super::world::dot(hit.normal, d);
            let strength = hit.material.reflectivity * cos.abs().max(0.05);
            let fall = (hit.t / self.max_range).powi(2);
            let lose = self.dropout + (1.0 - strength).max(0.0) * fall * 0.8;
            if rng.gen::<f32>() < lose {
                continue;
            }
            let r = hit.t + noise.sample(rng);
            let intensity = (strength * (1.0 - 0.5 * fall) * 255.0 + rng.gen_range(-4.0..4.0))
                .clamp(0.0, 255.0);
            out.push([beam[0] * r, beam[1] * r, beam[2] * r, intensity]);
        }
        out
    }
}

fn spinning(elevations: &[f32], columns: usize) -> Vec<V3> {
    let mut beams = Vec::with_capacity(elevations.len() * columns);
    for c in 0..columns {
        let az = std::f32::consts::TAU * c as f32 / columns as f32;
        for &el in elevations {
            beams.push([el.cos() * az.cos(), el.cos() * az.sin(), el.sin()]);
        }
    }
    beams
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::world::{Ground, World};
    use rand::SeedableRng;

    #[test]
    fn sensors_have_their_published_beam_counts() {
        assert_eq!(Lidar::ouster_os1_64(1024).rays_per_sweep(), 64 * 1024);
        assert_eq!(Lidar::velodyne_hdl64e(2083).rays_per_sweep(), 64 * 2083);
        assert_eq!(Lidar::sick_lms151_pushbroom(20.0).rays_per_sweep(), 541);
    }

    fn flat_world() -> World {
        World::new(
            Ground {
                waves: vec![],
                river: None,
            },
            vec![],
            [400.0, 400.0],
        )
    }

    #[test]
    fn a_roof_mount_hides_the_beams_that_hit_the_car() {
        let free = Lidar::velodyne_hdl64e(512);
        let roof = Lidar::velodyne_hdl64e(512).on_roof(1.0, 1.6, 0.8, 0.4);
        let blocked = roof.blocked.iter().filter(|&&b| b).count();
        assert!(blocked > 300 && blocked < roof.beams.len() / 4, "{blocked}");
        let pose = SensorPose {
            position: [200.0, 200.0, free.mount_height],
            yaw: 0.0,
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let near = |pts: &[[f32; 4]]| {
            pts.iter()
                .filter(|p| p[0] * p[0] + p[1] * p[1] < 16.0)
                .count()
        };
        let a = free.sweep(&flat_world(), &pose, &mut rng);
        let b = roof.sweep(&flat_world(), &pose, &mut rng);
        // The car's shadow: fewer ground returns within 4 m.
        assert!(near(&b) < near(&a) / 2, "{} vs {}", near(&b), near(&a));
    }

    #[test]
    fn a_moving_sweep_is_distorted() {
        let wall = crate::sim::world::Object::solid(
            crate::sim::world::Shape::cuboid([230.0, 200.0, 5.0], [1.0, 50.0, 5.0], 0.0),
            crate::sim::world::Material::BUILDING,
        );
        let world = World::new(
            Ground {
                waves: vec![],
                river: None,
            },
            vec![wall],
            [400.0, 400.0],
        );
        let mut lidar = Lidar::ouster_os1_64(256);
        lidar.range_noise = 1e-6;
        lidar.dropout = 0.0;
        let start = SensorPose {
            position: [200.0, 200.0, 1.9],
            yaw: 0.0,
        };
        let end = SensorPose {
            position: [201.0, 200.0, 1.9],
            ..start
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let fixed = lidar.sweep_moving(&world, &[], &start, &start, &mut rng);
        let moving = lidar.sweep_moving(&world, &[], &start, &end, &mut rng);
        // Points on the wall ahead (x ≈ 29 m from the start) come nearer as the sensor moves.
        let wall_x = |pts: &[[f32; 4]]| {
            let on: Vec<f32> = pts
                .iter()
                .filter(|p| p[0] > 25.0 && p[2] > 0.0)
                .map(|p| p[0])
                .collect();
            on.iter().sum::<f32>() / on.len().max(1) as f32
        };
        let (a, b) = (wall_x(&fixed), wall_x(&moving));
        assert!((a - 29.0).abs() < 0.05 && b < a - 0.2, "{a} {b}");
    }

    #[test]
    fn flat_ground_sweep_lies_at_minus_mount_height() {
        let world = World::new(
            Ground {
                waves: vec![],
                river: None,
            },
            vec![],
            [400.0, 400.0],
        );
        let lidar = Lidar::ouster_os1_64(256);
        let pose = SensorPose {
            position: [200.0, 200.0, lidar.mount_height],
            yaw: 0.7,
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let pts = lidar.sweep(&world, &pose, &mut rng);
        assert!(pts.len() > 1000);
        for p in &pts {
            assert!((p[2] + lidar.mount_height).abs() < 0.2, "z = {}", p[2]);
        }
    }
}
