//! Simulated LiDARs: ray patterns, range noise, dropout and intensity.
//!
//! Three sensor models stand in for the sensors of the real datasets: a SICK LMS-151 in
//! push-broom configuration (Oxford RobotCar), an Ouster OS1-64 (MulRan) and a Velodyne
//! HDL-64E (the PointNetVLAD in-house data). A sensor turns a pose into a set of rays; casting
//! them against a [`World`] gives points in the sensor frame.

use super::world::{normalize, World, V3};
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
}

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
        }
    }

    pub fn rays_per_sweep(&self) -> usize {
        self.beams.len()
    }

    /// One sweep from `pose`: points (x, y, z, intensity) in the sensor frame.
    pub fn sweep(&self, world: &World, pose: &SensorPose, rng: &mut impl Rng) -> Vec<[f32; 4]> {
        let noise = Normal::new(0.0f32, self.range_noise).unwrap();
        let mut out = Vec::with_capacity(self.beams.len() / 2);
        for &beam in &self.beams {
            let d = pose.rotate(beam);
            let mut pass = |porosity: f32| rng.gen::<f32>() < porosity;
            let Some(hit) = world.cast(pose.position, d, self.max_range, &mut pass) else {
                continue;
            };
            if hit.t < self.min_range {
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
