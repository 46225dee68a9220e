//! Procedural scene generation (placeholder single room while the families are written).
use glam::Vec2;
use super::{Prism, PrismKind, Room, Scene, SceneId};

pub fn generate(id: SceneId) -> Scene {
    let t = 0.1;
    let (w, h, ch) = (8.0f32, 6.0f32, 2.6f32);
    let prisms = vec![
        Prism::aabb(Vec2::new(0.0, 0.0), Vec2::new(w, t), ch, PrismKind::Wall),
        Prism::aabb(Vec2::new(0.0, h - t), Vec2::new(w, h), ch, PrismKind::Wall),
        Prism::aabb(Vec2::new(0.0, 0.0), Vec2::new(t, h), ch, PrismKind::Wall),
        Prism::aabb(Vec2::new(w - t, 0.0), Vec2::new(w, h), ch, PrismKind::Wall),
        Prism::oriented_box(Vec2::new(3.0, 3.0), Vec2::new(0.6, 0.4), 0.4, 0.75, PrismKind::Furniture),
        Prism::aabb(Vec2::new(5.0, 1.0), Vec2::new(6.0, 2.5), 1.8, PrismKind::Furniture),
    ];
    Scene { id, min: Vec2::ZERO, max: Vec2::new(w, h), ceiling_height: ch, prisms,
        rooms: vec![Room { min: Vec2::ZERO, max: Vec2::new(w, h) }], doors: vec![] }
}
