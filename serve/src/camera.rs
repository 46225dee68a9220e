//! The camera rule: a robot's depth frame turned into the policy's input.
//!
//! Both cameras are pinholes with square pixels and a horizontal optical
//! axis through the image centre, and depth is z-depth (distance along the
//! axis), so a point seen by both has the same depth in both: the rule is a
//! reprojection, not a resampling of values. Each pixel of the policy's
//! `side × side` view (its field of view `hfov`, vertical = horizontal)
//! takes the robot pixel its ray falls in (nearest neighbour: depth is
//! never blended across an object's edge). Where the policy's view reaches
//! beyond the robot's frame (a D455's 87° × 58° inside a 90° × 90° view:
//! thin side bands, wide top and bottom bands), and where the robot has no
//! reading (0, NaN, or nearer than its minimum range), the pixel gets what
//! an empty room shows there: below the horizon the floor at the camera's
//! height (`height / −slope`), at and above it the maximum depth. Readings
//! beyond the range are clipped to it, as in training.

use crate::ServeError;
use navthinker_proto::policy::{DepthUnit, Sensor};

/// The policy's camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PolicyCamera {
    pub side: usize,
    pub hfov_degrees: f32,
    pub height_m: f32,
    pub max_depth_m: f32,
}

/// A sensor checked and its frames' mapping onto the policy's view, built once per session.
#[derive(Debug, Clone)]
pub struct CameraPlan {
    pub width: usize,
    pub height: usize,
    pub unit: DepthUnit,
    max_range: f32,
    min_range: f32,
    /// Per policy pixel, the robot pixel it shows, or `u32::MAX` (outside the robot's view).
    source: Vec<u32>,
    /// Per policy pixel, what it shows without a reading (metres).
    fill: Vec<f32>,
    max_depth: f32,
    /// What was done, in words (for the OpenReply).
    pub rule: String,
    pub warnings: Vec<String>,
}

/// The largest frame side accepted, pixels.
pub const MAX_SIDE: u32 = 4096;

impl CameraPlan {
    /// Checks `s` (every field named in the error) and plans the mapping into `policy`.
    pub fn new(s: &Sensor, policy: &PolicyCamera) -> Result<CameraPlan, ServeError> {
        let (unit, max_range) = check_sensor(s, policy)?;
        let cam_h = if s.height_m > 0.0 { s.height_m } else { policy.height_m };
        let mut warnings = Vec::new();
        if (cam_h - policy.height_m).abs() > 0.1 {
            warnings.push(format!("the camera is {cam_h:.2} m above the floor; the policy was trained with {:.2} m, so the floor appears where it never did in training", policy.height_m));
        }
        let (w, h, n) = (s.width as usize, s.height as usize, policy.side);
        let f_src = w as f32 * 0.5 / (s.hfov_degrees.to_radians() * 0.5).tan();
        let (source, fill, covered) = reproject(w, h, f_src, policy, cam_h);
        let vfov = 2.0 * ((h as f32 * 0.5) / f_src).atan().to_degrees();
        let rule = format!(
            "{w} × {h} frame ({:.1}° × {vfov:.1}°) reprojected into the policy's {n} × {n} view ({:.1}° square), nearest pixel; {:.1} % of the view is seen, the rest and missing readings show an empty room (floor at {cam_h:.2} m below the horizon, {:.1} m above); readings clipped to [{:.2}, {max_range:.2}] m",
            s.hfov_degrees,
            policy.hfov_degrees,
            100.0 * covered as f32 / (n * n) as f32,
            policy.max_depth_m,
            s.min_range_m,
        );
        Ok(CameraPlan {
            width: w,
            height: h,
            unit,
            max_range,
            min_range: s.min_range_m,
            source,
            fill,
            max_depth: policy.max_depth_m,
            rule,
            warnings,
        })
    }

    /// The bytes one frame must have.
    pub fn frame_bytes(&self) -> usize {
        self.width * self.height * if self.unit == DepthUnit::MillimetresU16 { 2 } else { 4 }
    }

    /// The policy's normalized input (`depth / max_depth`, `side²` values) from one frame.
    pub fn convert(&self, bytes: &[u8], out: &mut [f32]) -> Result<(), ServeError> {
        if bytes.len() != self.frame_bytes() {
            return Err(ServeError::Invalid(format!(
                "depth: {} bytes, the session's sensor sends {} × {} {} = {} bytes",
                bytes.len(),
                self.width,
                self.height,
                if self.unit == DepthUnit::MillimetresU16 { "uint16" } else { "float32" },
                self.frame_bytes()
            )));
        }
        let read = |i: usize| -> f32 {
            match self.unit {
                DepthUnit::MillimetresU16 => {
                    u16::from_le_bytes([bytes[2 * i], bytes[2 * i + 1]]) as f32 * 0.001
                }
                _ => f32::from_le_bytes([
                    bytes[4 * i],
                    bytes[4 * i + 1],
                    bytes[4 * i + 2],
                    bytes[4 * i + 3],
                ]),
            }
        };
        let inv = 1.0 / self.max_depth;
        for (k, o) in out.iter_mut().enumerate() {
            let src = self.source[k];
            let d = if src == u32::MAX {
                self.fill[k]
            } else {
                let d = read(src as usize);
                // No reading (0, NaN, too near): what an empty room shows there.
                if !(d > self.min_range && d > 0.0) { self.fill[k] } else { d.min(self.max_range) }
            };
            *o = d.min(self.max_depth) * inv;
        }
        Ok(())
    }
}

/// The sensor's fields checked, each error naming its field: its depth unit
/// and its maximum range (capped at the policy's maximum depth).
fn check_sensor(s: &Sensor, policy: &PolicyCamera) -> Result<(DepthUnit, f32), ServeError> {
    let bad = |field: &str, m: String| ServeError::Invalid(format!("sensor.{field}: {m}"));
    if s.width == 0 || s.height == 0 || s.width > MAX_SIDE || s.height > MAX_SIDE {
        return Err(bad(
            "width",
            format!("{} × {} must be 1..={MAX_SIDE} pixels each way", s.width, s.height),
        ));
    }
    if !(s.hfov_degrees > 1.0 && s.hfov_degrees < 179.0) {
        return Err(bad("hfov_degrees", format!("{} must be in (1, 179)", s.hfov_degrees)));
    }
    let unit = DepthUnit::try_from(s.unit).unwrap_or(DepthUnit::Unspecified);
    if unit == DepthUnit::Unspecified {
        return Err(bad(
            "unit",
            format!("{} is not METRES_F32 (1) or MILLIMETRES_U16 (2)", s.unit),
        ));
    }
    for (f, v) in
        [("max_range_m", s.max_range_m), ("min_range_m", s.min_range_m), ("height_m", s.height_m)]
    {
        if !(v.is_finite() && v >= 0.0) {
            return Err(bad(f, format!("{v} must be a finite distance >= 0 (0: the default)")));
        }
    }
    let max_range = if s.max_range_m > 0.0 {
        s.max_range_m.min(policy.max_depth_m)
    } else {
        policy.max_depth_m
    };
    if s.min_range_m >= max_range {
        return Err(bad(
            "min_range_m",
            format!("{} must be below the maximum range {max_range}", s.min_range_m),
        ));
    }
    Ok((unit, max_range))
}

/// Each policy pixel's ray into the `w × h` robot frame (focal length
/// `f_src` pixels) for a camera `cam_h` above the floor: the robot pixel it
/// shows (`u32::MAX` outside the frame), its empty-room fill, and how many
/// pixels the frame covers.
fn reproject(
    w: usize,
    h: usize,
    f_src: f32,
    policy: &PolicyCamera,
    cam_h: f32,
) -> (Vec<u32>, Vec<f32>, usize) {
    let n = policy.side;
    let f_dst = n as f32 * 0.5 / (policy.hfov_degrees.to_radians() * 0.5).tan();
    let mut source = vec![u32::MAX; n * n];
    let mut fill = vec![policy.max_depth_m; n * n];
    let mut covered = 0usize;
    for v in 0..n {
        let y = (n as f32 * 0.5 - v as f32 - 0.5) / f_dst; // upward slope
        if y < 0.0 {
            fill[v * n..(v + 1) * n]
                .iter_mut()
                .for_each(|x| *x = (cam_h / -y).min(policy.max_depth_m));
        }
        for u in 0..n {
            let x = (u as f32 + 0.5 - n as f32 * 0.5) / f_dst;
            let (us, vs) = (w as f32 * 0.5 + x * f_src, h as f32 * 0.5 - y * f_src);
            if us >= 0.0 && vs >= 0.0 && (us as usize) < w && (vs as usize) < h {
                source[v * n + u] = (vs as usize * w + us as usize) as u32;
                covered += 1;
            }
        }
    }
    (source, fill, covered)
}

#[cfg(test)]
mod tests {
    use super::*;

    const POLICY: PolicyCamera =
        PolicyCamera { side: 8, hfov_degrees: 90.0, height_m: 1.25, max_depth_m: 10.0 };

    fn f32_frame(v: &[f32]) -> Vec<u8> {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    #[test]
    fn the_policys_own_camera_maps_pixel_for_pixel() {
        let s = Sensor {
            width: 8,
            height: 8,
            hfov_degrees: 90.0,
            unit: DepthUnit::MetresF32 as i32,
            ..Default::default()
        };
        let plan = CameraPlan::new(&s, &POLICY).unwrap();
        let frame: Vec<f32> = (0..64).map(|i| 0.5 + i as f32 * 0.1).collect();
        let mut out = vec![0.0; 64];
        plan.convert(&f32_frame(&frame), &mut out).unwrap();
        for i in 0..64 {
            assert!((out[i] - frame[i].min(10.0) / 10.0).abs() < 1e-6, "pixel {i}");
        }
        assert!(plan.rule.contains("100.0 % of the view"), "{}", plan.rule);
    }

    #[test]
    fn a_narrower_camera_leaves_bands_filled_as_an_empty_room() {
        // 87° × 58° (a D455-like 16:10 frame) into the 90° square view.
        let s = Sensor {
            width: 160,
            height: 100,
            hfov_degrees: 87.0,
            unit: DepthUnit::MillimetresU16 as i32,
            ..Default::default()
        };
        let plan = CameraPlan::new(&s, &PolicyCamera { side: 64, ..POLICY }).unwrap();
        let frame: Vec<u8> = (0..160 * 100).flat_map(|_| 2000u16.to_le_bytes()).collect();
        let mut out = vec![0.0; 64 * 64];
        plan.convert(&frame, &mut out).unwrap();
        // The centre sees the wall at 2 m; the top row nothing (max depth); the bottom row the floor.
        assert!((out[32 * 64 + 32] - 0.2).abs() < 1e-6);
        assert_eq!(out[0], 1.0);
        let slope = (32.0 - 63.0 - 0.5) / 32.0; // the bottom row's downward slope, focal 32 px at 90°
        assert!((out[63 * 64 + 32] - (1.25 / -slope) / 10.0).abs() < 1e-5, "{}", out[63 * 64 + 32]);
        // A reading of 0 is no reading.
        let mut holes = frame.clone();
        let centre = 50 * 160 + 80;
        holes[2 * centre] = 0;
        holes[2 * centre + 1] = 0;
        plan.convert(&holes, &mut out).unwrap();
        assert!(out.contains(&1.0));
    }

    #[test]
    fn bad_sensors_and_frames_name_the_field() {
        let ok = Sensor {
            width: 8,
            height: 8,
            hfov_degrees: 90.0,
            unit: DepthUnit::MetresF32 as i32,
            ..Default::default()
        };
        for (s, field) in [
            (Sensor { width: 0, ..ok }, "sensor.width"),
            (Sensor { hfov_degrees: f32::NAN, ..ok }, "sensor.hfov_degrees"),
            (Sensor { unit: 0, ..ok }, "sensor.unit"),
            (Sensor { unit: 7, ..ok }, "sensor.unit"),
            (Sensor { max_range_m: -1.0, ..ok }, "sensor.max_range_m"),
            (Sensor { min_range_m: 20.0, ..ok }, "sensor.min_range_m"),
        ] {
            let e = CameraPlan::new(&s, &POLICY).unwrap_err().to_string();
            assert!(e.contains(field), "{e}");
        }
        let plan = CameraPlan::new(&ok, &POLICY).unwrap();
        let e = plan.convert(&[0u8; 10], &mut [0.0; 64]).unwrap_err().to_string();
        assert!(e.contains("depth: 10 bytes") && e.contains("256 bytes"), "{e}");
        assert!(
            CameraPlan::new(&Sensor { height_m: 0.5, ..ok }, &POLICY).unwrap().warnings[0]
                .contains("0.50 m")
        );
    }
}
