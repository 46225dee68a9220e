//! The Foxglove messages a replay is drawn with: the scene, frames, bodies,
//! the camera, and what a lookahead policy imagined.

use foxglove::messages::{
    ArrowPrimitive, CameraCalibration, Color, CylinderPrimitive, FrameTransform, LinePrimitive,
    Point3, Pose, Quaternion, RawImage, SceneEntity, SceneUpdate, TextPrimitive, Timestamp,
    TriangleListPrimitive, Vector3, line_primitive,
};
use navthinker_env::render::SceneRenderer;
use navthinker_env::{Action, Env, Vec2, export};

use super::{ACTION_COLORS, ACTION_NAMES, CUTAWAY_BELOW_M, CUTAWAY_M, Decision};

pub(super) fn stamp(t_ns: u64) -> Timestamp {
    Timestamp::new((t_ns / 1_000_000_000) as u32, (t_ns % 1_000_000_000) as u32)
}

pub(super) fn color(c: [f64; 3], a: f64) -> Option<Color> {
    Some(Color { r: c[0], g: c[1], b: c[2], a })
}

pub(super) fn p3(x: f32, y: f32, z: f32) -> Point3 {
    Point3 { x: x as f64, y: y as f64, z: z as f64 }
}

pub(super) fn yaw_quat(yaw: f32) -> Quaternion {
    let h = yaw as f64 * 0.5;
    Quaternion { x: 0.0, y: 0.0, z: h.sin(), w: h.cos() }
}

/// The camera's optical frame (x right, y down, z forward) in the robot
/// frame (x forward, y left, z up).
pub const OPTICAL: Quaternion = Quaternion { x: -0.5, y: 0.5, z: -0.5, w: 0.5 };

pub(super) fn pose(x: f32, y: f32, z: f32, yaw: f32) -> Option<Pose> {
    Some(Pose {
        position: Some(Vector3 { x: x as f64, y: y as f64, z: z as f64 }),
        orientation: Some(yaw_quat(yaw)),
    })
}

pub(super) fn line(
    points: Vec<Point3>,
    thickness: f64,
    c: Option<Color>,
    kind: line_primitive::Type,
) -> LinePrimitive {
    LinePrimitive {
        r#type: kind as i32,
        pose: pose(0.0, 0.0, 0.0, 0.0),
        thickness,
        scale_invariant: false,
        points,
        color: c,
        colors: Vec::new(),
        indices: Vec::new(),
    }
}

pub(super) fn entity(id: &str, frame: &str, t_ns: u64) -> SceneEntity {
    SceneEntity {
        timestamp: Some(stamp(t_ns)),
        frame_id: frame.to_string(),
        id: id.to_string(),
        ..SceneEntity::default()
    }
}

pub(super) fn cylinder(
    x: f32,
    y: f32,
    z: f32,
    radius: f32,
    height: f32,
    c: Option<Color>,
) -> CylinderPrimitive {
    CylinderPrimitive {
        pose: pose(x, y, z + height * 0.5, 0.0),
        size: Some(Vector3 { x: 2.0 * radius as f64, y: 2.0 * radius as f64, z: height as f64 }),
        bottom_scale: 1.0,
        top_scale: 1.0,
        color: c,
    }
}

pub(super) fn arrow(
    x: f32,
    y: f32,
    z: f32,
    yaw: f32,
    length: f32,
    c: Option<Color>,
) -> ArrowPrimitive {
    ArrowPrimitive {
        pose: pose(x, y, z, yaw),
        shaft_length: length as f64 * 0.7,
        shaft_diameter: 0.04,
        head_length: length as f64 * 0.3,
        head_diameter: 0.1,
        color: c,
    }
}

pub(super) fn text(x: f32, y: f32, z: f32, s: String, c: Option<Color>) -> TextPrimitive {
    TextPrimitive {
        pose: pose(x, y, z, 0.0),
        billboard: true,
        font_size: 14.0,
        scale_invariant: true,
        color: c,
        text: s,
    }
}

/// The scene as `foxglove.SceneUpdate` entities in the world frame, split
/// into what a view from above shows and the cutaway: a procedural or map
/// scene's walls, furniture and floor, and its ceiling; a mesh scene's
/// triangles between [`CUTAWAY_BELOW_M`] under and [`CUTAWAY_M`] over the
/// robots' floor (shaded by height), and the others. Together they are every
/// triangle the depth camera sees.
pub fn scene_entities(env: &Env) -> (Vec<SceneEntity>, Vec<SceneEntity>) {
    let assets = env.assets();
    let (mut shown, mut cut) = (Vec::new(), Vec::new());
    match &assets.renderer {
        SceneRenderer::Mesh(m) => {
            let mesh = m.mesh();
            let floor = assets.floor_height;
            let (lo, hi) = (floor - CUTAWAY_BELOW_M, floor + CUTAWAY_M);
            let mut parts = [
                (
                    vec![u32::MAX; mesh.vertices.len()],
                    TriangleListPrimitive {
                        pose: pose(0.0, 0.0, 0.0, 0.0),
                        ..TriangleListPrimitive::default()
                    },
                ),
                (
                    vec![u32::MAX; mesh.vertices.len()],
                    TriangleListPrimitive {
                        pose: pose(0.0, 0.0, 0.0, 0.0),
                        color: color([0.7, 0.7, 0.75], 0.12),
                        ..TriangleListPrimitive::default()
                    },
                ),
            ];
            for t in &mesh.triangles {
                let vs = t.map(|i| mesh.vertices[i as usize]);
                let (zmin, zmax) = vs
                    .iter()
                    .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), v| (a.min(v.z), b.max(v.z)));
                let part = usize::from(zmin >= hi || zmax <= lo);
                let (remap, prim) = &mut parts[part];
                for &i in t {
                    if remap[i as usize] == u32::MAX {
                        remap[i as usize] = prim.points.len() as u32;
                        let v = mesh.vertices[i as usize];
                        prim.points.push(p3(v.x, v.y, v.z));
                        if part == 0 {
                            // Light at the floor, darker up the walls.
                            let s =
                                (0.85 - 0.35 * ((v.z - floor) / CUTAWAY_M).clamp(0.0, 1.0)) as f64;
                            prim.colors.push(Color { r: s, g: s, b: s * 1.04, a: 1.0 });
                        }
                    }
                    prim.indices.push(remap[i as usize]);
                }
            }
            let [(_, a), (_, b)] = parts;
            for (prim, id, out) in [(a, "scene", &mut shown), (b, "scene/cutaway", &mut cut)] {
                if !prim.indices.is_empty() {
                    let mut e = entity(id, "world", 0);
                    e.triangles.push(prim);
                    out.push(e);
                }
            }
        }
        SceneRenderer::Prisms(_) => {
            for (name, vertices, triangles) in export::scene_parts(&assets.scene) {
                let (c, a, out) = match name {
                    "walls" => ([0.55, 0.57, 0.62], 1.0, &mut shown),
                    "furniture" => ([0.62, 0.5, 0.38], 1.0, &mut shown),
                    "floor" => ([0.9, 0.9, 0.88], 1.0, &mut shown),
                    _ => ([0.7, 0.7, 0.75], 0.12, &mut cut),
                };
                let prim = TriangleListPrimitive {
                    pose: pose(0.0, 0.0, 0.0, 0.0),
                    points: vertices.iter().map(|v| p3(v[0], v[1], v[2])).collect(),
                    color: color(c, a),
                    colors: Vec::new(),
                    indices: triangles.iter().flatten().copied().collect(),
                };
                let mut e = entity(&format!("scene/{name}"), "world", 0);
                e.triangles.push(prim);
                out.push(e);
            }
        }
    }
    (shown, cut)
}

/// The pinhole model of the depth camera (Falcon's: square, `hfov`, pixel
/// centres at `u + 0.5`, so the principal point is `(S − 1) / 2` in the
/// ROS convention Foxglove uses).
pub fn calibration(frame: &str, side: usize, hfov_degrees: f32, t_ns: u64) -> CameraCalibration {
    let f = side as f64 * 0.5 / (hfov_degrees as f64 * 0.5).to_radians().tan();
    let c = (side as f64 - 1.0) * 0.5;
    CameraCalibration {
        timestamp: Some(stamp(t_ns)),
        frame_id: frame.to_string(),
        width: side as u32,
        height: side as u32,
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k: vec![f, 0.0, c, 0.0, f, c, 0.0, 0.0, 1.0],
        r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: vec![f, 0.0, c, 0.0, 0.0, f, c, 0.0, 0.0, 0.0, 1.0, 0.0],
    }
}

/// Robot frame → world for a robot at `(x, y, yaw)`.
pub(super) fn to_world(x: f32, y: f32, yaw: f32, p: [f32; 2]) -> Vec2 {
    let (s, c) = yaw.sin_cos();
    Vec2::new(x + c * p[0] - s * p[1], y + s * p[0] + c * p[1])
}

/// Where a robot at `(x, y, yaw)` would be after `action` if nothing stopped it.
pub fn after(action: Action, x: f32, y: f32, yaw: f32, forward: f32, turn: f32) -> (f32, f32, f32) {
    match action {
        Action::Stop => (x, y, yaw),
        Action::Forward => (x + forward * yaw.cos(), y + forward * yaw.sin(), yaw),
        Action::TurnLeft => (x, y, yaw + turn),
        Action::TurnRight => (x, y, yaw - turn),
    }
}

/// How far the discrete actions move a robot.
#[derive(Debug, Clone, Copy)]
pub struct Motion {
    pub forward: f32,
    /// Radians.
    pub turn: f32,
}

/// What a decision's imagination looks like, as two entities `id` in
/// `frame` for a robot at `(x, y, z, yaw)` there: the humans the trajectory
/// head predicts after the executed action (`/predicted/humans`), and, for
/// every candidate action, the robot's move, the humans predicted after it
/// (faint) and a label with its probability and nearest predicted human
/// (`/lookahead`). `None` without a lookahead.
pub fn imagination(
    id: &str,
    frame: &str,
    (x0, y0, z, yaw0): (f32, f32, f32, f32),
    d: &Decision<'_>,
    m: Motion,
    t: u64,
) -> Option<(SceneEntity, SceneEntity)> {
    let l = d.lookahead?;
    let na = l.nearest.len();
    if na == 0 || l.presence.len() % na != 0 {
        return None;
    }
    let nh = l.presence.len() / na;
    let tt = l.predicted.len() / (na * nh * 2).max(1);
    if tt == 0 || l.predicted.len() != na * nh * tt * 2 {
        return None;
    }
    // The humans the trajectory head predicts after action `a`, from the pose the action leads to.
    let humans_after = |a: usize, thickness: f64, alpha: f64, c: [f64; 3]| -> Vec<LinePrimitive> {
        let Some(act) = Action::from_index(a) else { return Vec::new() };
        let (x, y, yaw) = after(act, x0, y0, yaw0, m.forward, m.turn);
        (0..nh)
            .filter(|&h| l.presence[a * nh + h] >= l.threshold)
            .map(|h| {
                let pts = (0..tt).map(|j| {
                    let o = ((a * nh + h) * tt + j) * 2;
                    let q = to_world(x, y, yaw, [l.predicted[o], l.predicted[o + 1]]);
                    p3(q.x, q.y, z + 0.08)
                });
                line(
                    pts.collect(),
                    thickness,
                    color(c, alpha * l.presence[a * nh + h] as f64),
                    line_primitive::Type::LineStrip,
                )
            })
            .collect()
    };
    let chosen = d.action as usize;
    let mut predicted = entity(id, frame, t);
    predicted.lines = humans_after(chosen, 0.06, 1.0, [0.75, 0.1, 0.75]);
    let mut look = entity(id, frame, t);
    for a in 0..na.min(Action::COUNT) {
        let Some(act) = Action::from_index(a) else { continue };
        let c = ACTION_COLORS[a];
        let p = d.probs.and_then(|p| p.get(a)).copied().unwrap_or(0.0);
        let (x, y, yaw) = after(act, x0, y0, yaw0, m.forward, m.turn);
        let h = z + 0.1;
        let pts = move_points(act, (x0, y0, yaw0), (x, y, yaw), h);
        let width = 0.02 + 0.08 * p as f64;
        look.lines.push(line(
            pts,
            width,
            color(c, if a == chosen { 1.0 } else { 0.6 }),
            line_primitive::Type::LineStrip,
        ));
        look.lines.extend(humans_after(a, 0.02, 0.5, c));
        let near = l.nearest[a];
        let near = if near.is_finite() { format!("{near:.1} m") } else { "none".into() };
        let tip = to_world(x, y, yaw, [0.55, 0.0]);
        look.texts.push(text(
            tip.x,
            tip.y,
            h + 0.1,
            format!("{} p={p:.2} nearest {near}", ACTION_NAMES[a]),
            color(c, 1.0),
        ));
    }
    Some((predicted, look))
}

/// How `act` moves a robot from `(x0, y0, yaw0)` to `(x, y, yaw)`, drawn at
/// height `h`.
fn move_points(
    act: Action,
    (x0, y0, yaw0): (f32, f32, f32),
    (x, y, yaw): (f32, f32, f32),
    h: f32,
) -> Vec<Point3> {
    // The move: a segment forward, an arc for a turn, a ring for STOP.
    match act {
        Action::Forward => vec![p3(x0, y0, h), p3(x, y, h)],
        Action::TurnLeft | Action::TurnRight => (0..=8)
            .map(|i| yaw0 + (yaw - yaw0) * i as f32 / 8.0)
            .map(|th| p3(x0 + 0.45 * th.cos(), y0 + 0.45 * th.sin(), h))
            .collect(),
        Action::Stop => (0..=12)
            .map(|i| i as f32 / 12.0 * std::f32::consts::TAU)
            .map(|th| p3(x0 + 0.12 * th.cos(), y0 + 0.12 * th.sin(), h))
            .collect(),
    }
}

/// A scene update of one entity.
pub fn update(e: SceneEntity) -> SceneUpdate {
    SceneUpdate { deletions: Vec::new(), entities: vec![e] }
}

/// A goal at polar `(rho, phi)` in `frame` (a robot's own), with the robot's
/// heading there, as one entity `goal`.
pub fn goal_update(frame: &str, [rho, phi]: [f32; 2], t: u64) -> SceneUpdate {
    let (gx, gy) = (rho * phi.cos(), rho * phi.sin());
    let mut e = entity("goal", frame, t);
    e.arrows.push(arrow(0.0, 0.0, 0.3, 0.0, 0.5, color([0.2, 0.4, 0.95], 1.0)));
    e.cylinders.push(cylinder(gx, gy, 0.0, 0.2, 0.02, color([0.1, 0.8, 0.3], 0.5)));
    e.lines.push(line(
        vec![p3(0.0, 0.0, 0.05), p3(gx, gy, 0.05)],
        0.02,
        color([0.1, 0.6, 0.2], 0.8),
        line_primitive::Type::LineStrip,
    ));
    e.texts.push(text(gx, gy, 0.3, format!("goal {rho:.2} m"), color([0.1, 0.6, 0.2], 1.0)));
    update(e)
}

/// A depth frame in metres as a `foxglove.RawImage` (`32FC1`, row 0 = top) in `frame`.
pub fn depth_image(frame: &str, side: usize, metres: &[f32], t: u64) -> RawImage {
    let data: Vec<u8> = metres.iter().flat_map(|x| x.to_le_bytes()).collect();
    RawImage {
        timestamp: Some(stamp(t)),
        frame_id: frame.to_string(),
        width: side as u32,
        height: side as u32,
        encoding: "32FC1".into(),
        step: (side * 4) as u32,
        data: data.into(),
    }
}

/// `parent → child` for a child at `(x, y, z, yaw)` in the parent.
pub fn transform(
    parent: &str,
    child: &str,
    (x, y, z, yaw): (f32, f32, f32, f32),
    t: u64,
) -> FrameTransform {
    FrameTransform {
        timestamp: Some(stamp(t)),
        parent_frame_id: parent.into(),
        child_frame_id: child.into(),
        translation: Some(Vector3 { x: x as f64, y: y as f64, z: z as f64 }),
        rotation: Some(yaw_quat(yaw)),
    }
}

/// `robot → camera`: the optical frame `height` above the robot's origin.
pub fn camera_transform(robot: &str, camera: &str, height: f32, t: u64) -> FrameTransform {
    FrameTransform {
        timestamp: Some(stamp(t)),
        parent_frame_id: robot.into(),
        child_frame_id: camera.into(),
        translation: Some(Vector3 { x: 0.0, y: 0.0, z: height as f64 }),
        rotation: Some(OPTICAL),
    }
}
