//! Triangle meshes of real scenes: glTF 2.0 / GLB, PLY and OBJ in, one
//! world-frame triangle soup out (z up, metres; DESIGN §3 "Frames").
//!
//! Readers: the `gltf` crate (the reference Rust glTF reader; its JSON
//! validation names unsupported required extensions), `ply-rs-bw` (the
//! maintained fork of `ply-rs`: ASCII and binary PLY, any property layout),
//! `tobj` (tinyobjloader's port: negative indices, polygons, comments). Each
//! gives positions and index lists; everything after that (axis and unit
//! conversion, degenerate triangles, checks) is ours and the same for all
//! three.
//!
//! Up axis and unit come from [`MeshOptions`] or are detected, and
//! [`LoadedMesh`] says which was used and why:
//!
//! * **up**: a Habitat stage config beside the file (`<stem>.stage_config.json`,
//!   its `up` vector) or else the format's convention: glTF is y up by
//!   specification, OBJ by custom, PLY scans z up. (Extent and surface
//!   statistics cannot tell a room from the same room on its side: Habitat's
//!   van-gogh room is deeper than it is tall.)
//! * **unit**: metres unless the largest extent exceeds 300 units, then
//!   millimetres (CAD and Sketchfab exports); centimetres only when given.
//!
//! A y-up file maps to the world as Habitat maps its y-up frame (DESIGN §3):
//! file (x, y, z) → world (x, −z, y). A z-up file is already in the world frame.

mod convert;
pub mod floor;
pub mod import;
mod read;

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use glam::Vec3;

use crate::EnvError;
use convert::from_raw;

/// The file's up axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UpAxis {
    /// y up (glTF's convention, Habitat's world): file (x, y, z) → world (x, −z, y).
    Y,
    /// z up (the world frame; most PLY scans): unchanged.
    Z,
}

impl FromStr for UpAxis {
    type Err = EnvError;
    fn from_str(s: &str) -> Result<Self, EnvError> {
        match s {
            "y" | "Y" | "+y" => Ok(UpAxis::Y),
            "z" | "Z" | "+z" => Ok(UpAxis::Z),
            _ => Err(EnvError::config(
                "up",
                format!("`{s}` is not an up axis (expected `y` or `z`)"),
            )),
        }
    }
}

impl fmt::Display for UpAxis {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            UpAxis::Y => "y",
            UpAxis::Z => "z",
        })
    }
}

/// The file's length unit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Unit {
    M,
    Cm,
    Mm,
}

impl Unit {
    /// Metres per file unit.
    pub fn scale(self) -> f32 {
        match self {
            Unit::M => 1.0,
            Unit::Cm => 0.01,
            Unit::Mm => 0.001,
        }
    }
}

impl FromStr for Unit {
    type Err = EnvError;
    fn from_str(s: &str) -> Result<Self, EnvError> {
        match s {
            "m" => Ok(Unit::M),
            "cm" => Ok(Unit::Cm),
            "mm" => Ok(Unit::Mm),
            _ => Err(EnvError::config(
                "unit",
                format!("`{s}` is not a unit (expected `m`, `cm` or `mm`)"),
            )),
        }
    }
}

impl fmt::Display for Unit {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Unit::M => "m",
            Unit::Cm => "cm",
            Unit::Mm => "mm",
        })
    }
}

/// How to read a mesh file; `None` fields are detected.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MeshOptions {
    pub up: Option<UpAxis>,
    pub unit: Option<Unit>,
}

/// The file formats read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MeshFormat {
    Gltf,
    Ply,
    Obj,
}

impl MeshFormat {
    /// From the file name's extension (`.glb`, `.gltf`, `.ply`, `.obj`, any case).
    pub fn of(path: &Path) -> Result<MeshFormat, EnvError> {
        let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
        match ext.as_deref() {
            Some("glb" | "gltf") => Ok(MeshFormat::Gltf),
            Some("ply") => Ok(MeshFormat::Ply),
            Some("obj") => Ok(MeshFormat::Obj),
            _ => Err(EnvError::mesh(
                path,
                "unknown mesh format: expected a .glb, .gltf, .ply or .obj file",
            )),
        }
    }

    fn conventional_up(self) -> UpAxis {
        match self {
            MeshFormat::Gltf | MeshFormat::Obj => UpAxis::Y,
            MeshFormat::Ply => UpAxis::Z,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            MeshFormat::Gltf => "glTF",
            MeshFormat::Ply => "PLY",
            MeshFormat::Obj => "OBJ",
        }
    }
}

/// An indexed triangle mesh in the world frame (z up, metres).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TriMesh {
    pub vertices: Vec<Vec3>,
    pub triangles: Vec<[u32; 3]>,
}

impl TriMesh {
    /// Axis-aligned bounds `(min, max)`; `None` when there are no vertices.
    pub fn bounds(&self) -> Option<(Vec3, Vec3)> {
        let mut it = self.triangles.iter().flatten().map(|&i| self.vertices[i as usize]);
        let first = it.next()?;
        Some(it.fold((first, first), |(lo, hi), v| (lo.min(v), hi.max(v))))
    }

    /// The corners of triangle `t`.
    pub fn triangle(&self, t: usize) -> [Vec3; 3] {
        let [a, b, c] = self.triangles[t];
        [self.vertices[a as usize], self.vertices[b as usize], self.vertices[c as usize]]
    }

    /// Total surface area, m².
    pub fn area(&self) -> f32 {
        (0..self.triangles.len())
            .map(|t| {
                let [a, b, c] = self.triangle(t);
                (b - a).cross(c - a).length() * 0.5
            })
            .sum()
    }
}

/// Why an up axis or unit was chosen.
#[derive(Debug, Clone, PartialEq)]
pub enum Choice<T> {
    Given(T),
    Detected(T, String),
}

impl<T: Copy> Choice<T> {
    pub fn value(&self) -> T {
        match self {
            Choice::Given(v) | Choice::Detected(v, _) => *v,
        }
    }
}

impl<T: fmt::Display> fmt::Display for Choice<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Choice::Given(v) => write!(f, "{v} (given)"),
            Choice::Detected(v, why) => write!(f, "{v} (detected: {why})"),
        }
    }
}

/// A mesh read from a file and converted to the world frame.
#[derive(Debug, Clone)]
pub struct LoadedMesh {
    pub path: PathBuf,
    pub format: MeshFormat,
    pub mesh: TriMesh,
    pub up: Choice<UpAxis>,
    pub unit: Choice<Unit>,
    /// Triangles in the file (after triangulating polygons).
    pub file_triangles: usize,
    /// Zero-area triangles dropped.
    pub degenerate: usize,
}

impl LoadedMesh {
    /// One line: format, triangles, up axis, unit and world extent.
    pub fn describe(&self) -> String {
        let (lo, hi) = self.mesh.bounds().unwrap_or_default();
        let e = hi - lo;
        format!(
            "{} mesh {}: {} triangles ({} degenerate dropped), up {}, unit {}, extent {:.2} × {:.2} × {:.2} m",
            self.format.name(),
            self.path.display(),
            self.mesh.triangles.len(),
            self.degenerate,
            self.up,
            self.unit,
            e.x,
            e.y,
            e.z
        )
    }
}

/// Largest horizontal extent accepted, metres: beyond it the unit is wrong.
pub const MAX_EXTENT_M: f32 = 1000.0;

/// Reads the mesh at `path` and converts it to the world frame.
///
/// Errors name the file: unknown format, unreadable or malformed file, an
/// unsupported glTF extension (e.g. `EXT_meshopt_compression`), indices out
/// of range, no triangles, non-finite coordinates, an extent that says the
/// unit is wrong.
pub fn load(path: &Path, opts: &MeshOptions) -> Result<LoadedMesh, EnvError> {
    let format = MeshFormat::of(path)?;
    let raw = match format {
        MeshFormat::Gltf => read::gltf(path)?,
        MeshFormat::Ply => read::ply(path)?,
        MeshFormat::Obj => read::obj(path)?,
    };
    from_raw(path, format, raw, opts)
}

/// Scene file extensions tried, in order, for a `scene_id` whose file is not
/// in the scene directory under its own name.
pub const SCENE_EXTENSIONS: [&str; 5] = ["glb", "gltf", "mesh.ply", "ply", "obj"];

/// The file an episode's `scene_id` names, found as habitat-lab finds it: a
/// leading `data/scene_datasets/` is dropped and the rest joined to
/// `scene_dir`; failing that, the file name alone in `scene_dir`; failing
/// that, the same stem with another extension of [`SCENE_EXTENSIONS`] there. `aliases`
/// (file name → file name in `scene_dir`) stand in for scenes stored under
/// another name or format, e.g. `van-gogh-room.glb` → `van-gogh-room.mesh.ply`.
/// A directory with a `scene.json` (an imported scene) counts as found.
/// The error lists every place tried.
pub fn resolve_scene_file(
    scene_id: &str,
    scene_dir: &Path,
    aliases: &[(String, String)],
) -> Result<PathBuf, EnvError> {
    let rel = scene_id.strip_prefix("data/scene_datasets/").unwrap_or(scene_id);
    let name = Path::new(rel).file_name().and_then(|n| n.to_str()).unwrap_or(rel);
    let mut tried = Vec::new();
    let mut candidates = vec![scene_dir.join(rel), scene_dir.join(name)];
    if let Some((_, to)) = aliases.iter().find(|(from, _)| from == name || from == rel) {
        candidates.insert(0, scene_dir.join(to));
    }
    if Path::new(rel).is_absolute() {
        candidates.insert(0, PathBuf::from(rel));
    }
    // The same scene in another format beside it (habitat-sim ships
    // `van-gogh-room.glb` also as `van-gogh-room.mesh.ply`).
    let stem = name.split('.').next().unwrap_or(name);
    if !stem.is_empty() {
        candidates.extend(
            SCENE_EXTENSIONS
                .iter()
                .map(|ext| scene_dir.join(format!("{stem}.{ext}")))
                .filter(|c| c.file_name() != Path::new(name).file_name()),
        );
    }
    for c in candidates {
        // A file, or a directory written by `scene import`.
        if c.is_file() || c.join("scene.json").is_file() {
            return Ok(c);
        }
        tried.push(c.display().to_string());
    }
    Err(EnvError::mesh(
        scene_id,
        format!(
            "scene file not found (tried {}); set --scene-dir or episodes.scene_dir, or an alias",
            tried.join(", ")
        ),
    ))
}

/// Positions and triangles as the file has them.
pub(crate) struct RawMesh {
    pub positions: Vec<[f32; 3]>,
    pub triangles: Vec<[u32; 3]>,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn raw(points: &[[f32; 3]], tris: &[[u32; 3]]) -> RawMesh {
        RawMesh { positions: points.to_vec(), triangles: tris.to_vec() }
    }

    fn room(w: f32, d: f32, h: f32, y_up: bool) -> RawMesh {
        // Two floor triangles and one tall "wall" triangle.
        let p = |x: f32, y: f32, z: f32| if y_up { [x, z, -y] } else { [x, y, z] };
        raw(
            &[p(0.0, 0.0, 0.0), p(w, 0.0, 0.0), p(w, d, 0.0), p(0.0, d, 0.0), p(0.0, 0.0, h)],
            &[[0, 1, 2], [0, 2, 3], [0, 1, 4]],
        )
    }

    #[test]
    fn up_axis_and_unit_are_detected_and_said() {
        let m = from_raw(
            Path::new("a.glb"),
            MeshFormat::Gltf,
            room(12.0, 11.0, 2.7, true),
            &MeshOptions::default(),
        )
        .unwrap();
        assert_eq!(m.up.value(), UpAxis::Y);
        assert_eq!(m.unit.value(), Unit::M);
        let (lo, hi) = m.mesh.bounds().unwrap();
        assert!((hi - lo - Vec3::new(12.0, 11.0, 2.7)).abs().max_element() < 1e-5, "{lo} {hi}");
        assert!(m.describe().contains("detected"));
        // The same room written z up, in millimetres, as a PLY.
        let mm = room(12000.0, 11000.0, 2700.0, false);
        let m = from_raw(Path::new("a.ply"), MeshFormat::Ply, mm, &MeshOptions::default()).unwrap();
        assert_eq!((m.up.value(), m.unit.value()), (UpAxis::Z, Unit::Mm));
        let (lo, hi) = m.mesh.bounds().unwrap();
        assert!((hi - lo - Vec3::new(12.0, 11.0, 2.7)).abs().max_element() < 1e-4);
    }

    #[test]
    fn y_up_maps_as_habitat_does() {
        // File (x, y, z) → world (x, −z, y).
        let r = raw(&[[1.0, 2.0, 3.0], [1.0, 2.5, 3.0], [1.5, 2.0, 3.0]], &[[0, 1, 2]]);
        let m = from_raw(
            Path::new("a.obj"),
            MeshFormat::Obj,
            r,
            &MeshOptions { up: Some(UpAxis::Y), unit: Some(Unit::M) },
        )
        .unwrap();
        assert_eq!(m.mesh.vertices[0], Vec3::new(1.0, -3.0, 2.0));
    }

    #[test]
    fn scene_ids_resolve_as_habitat_lab_resolves_them() {
        let dir = std::env::temp_dir().join(format!("navthinker-resolve-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("hm3d/val/00800")).unwrap();
        std::fs::write(dir.join("hm3d/val/00800/a.glb"), b"").unwrap();
        std::fs::write(dir.join("room.mesh.ply"), b"").unwrap();
        let none: &[(String, String)] = &[];
        assert_eq!(
            resolve_scene_file("data/scene_datasets/hm3d/val/00800/a.glb", &dir, none).unwrap(),
            dir.join("hm3d/val/00800/a.glb")
        );
        assert_eq!(
            resolve_scene_file("hm3d/val/00800/a.glb", &dir, none).unwrap(),
            dir.join("hm3d/val/00800/a.glb")
        );
        let alias = [("room.glb".to_string(), "room.mesh.ply".to_string())];
        assert_eq!(
            resolve_scene_file("data/scene_datasets/habitat-test-scenes/room.glb", &dir, &alias)
                .unwrap(),
            dir.join("room.mesh.ply")
        );
        // Without the alias: the same stem in another format.
        assert_eq!(
            resolve_scene_file("data/scene_datasets/habitat-test-scenes/room.glb", &dir, none)
                .unwrap(),
            dir.join("room.mesh.ply")
        );
        let e = resolve_scene_file("data/scene_datasets/x/missing.glb", &dir, none)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("missing.glb") && e.contains("tried") && e.contains("--scene-dir"),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn bad_meshes_are_refused_with_reasons() {
        let opts = MeshOptions::default();
        let e =
            from_raw(Path::new("x.ply"), MeshFormat::Ply, raw(&[[0.0; 3]], &[[0, 1, 2]]), &opts)
                .unwrap_err()
                .to_string();
        assert!(e.contains("x.ply") && e.contains("vertex index"), "{e}");
        let e = from_raw(Path::new("x.ply"), MeshFormat::Ply, raw(&[[0.0; 3]], &[]), &opts)
            .unwrap_err()
            .to_string();
        assert!(e.contains("no triangles"), "{e}");
        let e = from_raw(
            Path::new("x.ply"),
            MeshFormat::Ply,
            raw(&[[0.0; 3], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], &[[0, 1, 2]]),
            &opts,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("zero area"), "{e}");
        let e = from_raw(
            Path::new("x.ply"),
            MeshFormat::Ply,
            raw(&[[0.0; 3], [f32::NAN, 0.0, 0.0], [2.0, 1.0, 0.0]], &[[0, 1, 2]]),
            &opts,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("non-finite"), "{e}");
        // A 100 km room: metres given for a millimetre file.
        let big = room(100_000.0, 90_000.0, 2_700.0, false);
        let e = from_raw(
            Path::new("x.ply"),
            MeshFormat::Ply,
            big,
            &MeshOptions { up: None, unit: Some(Unit::M) },
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("100.0 km") && e.contains("unit is wrong"), "{e}");
        assert!(
            MeshFormat::of(Path::new("scene.fbx"))
                .unwrap_err()
                .to_string()
                .contains("unknown mesh format")
        );
    }
}
