//! [`MeshRenderer`]: the depth of a mesh scene, by BVH ray casting.

use glam::Vec2;

use super::{Camera, Cylinder};

/// Renders a mesh scene's depth for the simulator: the robot's camera
/// `camera.height` above the level's floor, the same sensor as the
/// procedural scenes' [`crate::render::DepthRenderer`].
#[derive(Debug)]
pub struct MeshRenderer {
    mesh: std::sync::Arc<crate::mesh::TriMesh>,
    bvh: std::sync::Arc<crate::raycast::Bvh>,
    camera: Camera,
    floor: f32,
}

impl MeshRenderer {
    /// # Panics
    /// When `camera` fails [`Camera::validate`].
    pub fn new(
        mesh: std::sync::Arc<crate::mesh::TriMesh>,
        bvh: std::sync::Arc<crate::raycast::Bvh>,
        camera: Camera,
        floor: f32,
    ) -> MeshRenderer {
        if let Err(e) = camera.validate() {
            panic!("MeshRenderer::new: {e}");
        }
        MeshRenderer { mesh, bvh, camera, floor }
    }

    /// The world-frame mesh.
    pub fn mesh(&self) -> &crate::mesh::TriMesh {
        &self.mesh
    }

    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    pub fn bvh(&self) -> &crate::raycast::Bvh {
        &self.bvh
    }

    /// The frame from `position` on the floor looking along `yaw`, values times `scale`.
    ///
    /// # Panics
    /// When `out.len() != N·N`.
    pub fn render_scaled(
        &self,
        position: Vec2,
        yaw: f32,
        dynamic: &[Cylinder],
        out: &mut [f32],
        scale: f32,
    ) {
        let c = &self.camera;
        let eye = glam::Vec3::new(position.x, position.y, self.floor + c.height);
        let view = crate::raycast::View::with_hfov(
            c.resolution,
            c.resolution,
            c.hfov,
            eye,
            yaw,
            c.max_depth,
        );
        crate::raycast::render(&self.bvh, &view, self.floor, dynamic, out, scale);
    }
}
