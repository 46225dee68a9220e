//! What a robot observes: its goal's GPS-compass reading, its depth frame,
//! and which humans that frame shows.

use glam::Vec2;

use super::Env;
use crate::episode::wrap_angle;
use crate::render::{Cylinder, RenderScratch};

impl Env {
    /// Goal in polar coordinates relative to robot `k`: `[ρ, φ]`, φ
    /// counter-clockwise from the heading (Habitat's `pointgoal_with_gps_compass`).
    pub fn gps_compass(&self, k: usize) -> [f32; 2] {
        let r = &self.robots[k];
        let d = r.goal - r.position;
        [d.length(), wrap_angle(d.y.atan2(d.x) - r.yaw)]
    }

    /// Renders robot `k`'s depth (metres) into `out`; humans and the other
    /// robots are cylinders in it.
    pub fn render_depth(&mut self, k: usize, scratch: &mut RenderScratch, out: &mut [f32]) {
        self.render_depth_scaled(k, scratch, out, 1.0);
    }

    /// [`Env::render_depth`] times `scale` (`1 / max_depth` gives the
    /// policy's normalised depth in [0, 1]).
    pub fn render_depth_scaled(
        &mut self,
        k: usize,
        scratch: &mut RenderScratch,
        out: &mut [f32],
        scale: f32,
    ) {
        self.cylinders.clear();
        let hc = &self.cfg.humans;
        for i in 0..self.humans.len() {
            self.cylinders.push(Cylinder {
                center: self.crowd.position(i),
                radius: hc.radius,
                height: hc.height,
            });
        }
        for (j, r) in self.robots.iter().enumerate() {
            if j != k {
                self.cylinders.push(Cylinder {
                    center: r.position,
                    radius: self.cfg.robot.radius,
                    height: self.cfg.robot.height,
                });
            }
        }
        let r = &self.robots[k];
        self.assets.renderer.render_scaled(r.position, r.yaw, &self.cylinders, scratch, out, scale);
    }

    /// Which humans robot `k`'s camera sees in `depth`, the frame just
    /// rendered for it by [`Env::render_depth_scaled`] with `scale`:
    /// `out[i] = 1` when at least one pixel shows human `i`'s cylinder, i.e.
    /// the pixel's ray enters the cylinder (within its height and
    /// `max_depth`) and the rendered depth there is not nearer than that
    /// entry (nothing stands in front). The test follows the renderer's
    /// geometry exactly, so it agrees with the picture the policy gets.
    ///
    /// # Panics
    /// When `depth` is not the camera's resolution² values.
    pub fn visible_humans(&self, k: usize, depth: &[f32], scale: f32, out: &mut [f32]) {
        out.fill(0.0);
        let cam = *self.assets.renderer.camera();
        let n = cam.resolution;
        assert_eq!(depth.len(), n * n, "visible_humans needs the robot's rendered frame");
        let ceiling = self.assets.scene.ceiling_height;
        let r = &self.robots[k];
        let (sin, cos) = r.yaw.sin_cos();
        let (fwd, right) = (Vec2::new(cos, sin), Vec2::new(sin, -cos));
        let hc = &self.cfg.humans;
        let (rad, height) = (hc.radius, hc.height.min(ceiling));
        let tol = 1e-3 * cam.max_depth.max(1.0);
        for (i, o) in out.iter_mut().enumerate().take(self.humans.len()) {
            let q = self.crowd.position(i) - r.position;
            let (z, x) = (q.dot(fwd), q.dot(right));
            if z + rad <= 0.0 {
                continue;
            }
            'columns: for u in 0..n {
                let (sx, _) = cam.pixel_slopes(0, u);
                // Entry of the 2-D ray s·(1, sx) into the circle |(z, x) − s·(1, sx)| = rad.
                let a = 1.0 + sx * sx;
                let b = z + x * sx;
                let disc = b * b - a * (z * z + x * x - rad * rad);
                if disc < 0.0 {
                    continue;
                }
                let s_in = ((b - disc.sqrt()) / a).max(0.0);
                if s_in > cam.max_depth {
                    continue;
                }
                for v in 0..n {
                    let (_, sy) = cam.pixel_slopes(v, u);
                    let y = cam.height + s_in * sy;
                    if (0.0..=height).contains(&y) && depth[v * n + u] / scale >= s_in - tol {
                        *o = 1.0;
                        break 'columns;
                    }
                }
            }
        }
    }
}
