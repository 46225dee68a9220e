//! From a file's positions and triangles to a world-frame [`LoadedMesh`]: checks, the up axis
//! and unit (given or detected), the axis mapping, and zero-area triangles dropped.

use std::path::Path;

use glam::Vec3;

use super::{
    Choice, LoadedMesh, MAX_EXTENT_M, MeshFormat, MeshOptions, RawMesh, TriMesh, Unit, UpAxis,
};
use crate::EnvError;

/// Converts `raw` (read from `path` as `format`) to the world frame.
pub(super) fn from_raw(
    path: &Path,
    format: MeshFormat,
    raw: RawMesh,
    opts: &MeshOptions,
) -> Result<LoadedMesh, EnvError> {
    check_raw(path, &raw)?;
    let ext = used_extent(&raw);
    let up = match opts.up {
        Some(u) => Choice::Given(u),
        None => detect_up(path, format)?,
    };
    let largest = ext.iter().copied().fold(0.0f32, f32::max);
    let unit = match opts.unit {
        Some(u) => Choice::Given(u),
        None if largest > 300.0 => {
            Choice::Detected(Unit::Mm, format!("largest extent {largest:.0} units > 300"))
        }
        None => Choice::Detected(Unit::M, format!("largest extent {largest:.2} units ≤ 300")),
    };
    let s = unit.value().scale();
    check_scale(path, ext, largest, up.value(), unit.value())?;
    let vertices: Vec<Vec3> = raw
        .positions
        .iter()
        .map(|p| {
            let v = match up.value() {
                UpAxis::Z => Vec3::new(p[0], p[1], p[2]),
                UpAxis::Y => Vec3::new(p[0], -p[2], p[1]),
            };
            v * s
        })
        .collect();
    let file_triangles = raw.triangles.len();
    let triangles: Vec<[u32; 3]> = raw
        .triangles
        .into_iter()
        .filter(|&[a, b, c]| {
            let (a, b, c) = (vertices[a as usize], vertices[b as usize], vertices[c as usize]);
            (b - a).cross(c - a).length_squared() > 0.0
        })
        .collect();
    let degenerate = file_triangles - triangles.len();
    if triangles.is_empty() {
        return Err(EnvError::mesh(path, format!("all {file_triangles} triangles have zero area")));
    }
    Ok(LoadedMesh {
        path: path.to_path_buf(),
        format,
        mesh: TriMesh { vertices, triangles },
        up,
        unit,
        file_triangles,
        degenerate,
    })
}

/// Errors on an index out of range, no triangles, or a non-finite coordinate.
fn check_raw(path: &Path, raw: &RawMesh) -> Result<(), EnvError> {
    let n = raw.positions.len();
    if let Some((t, tri)) =
        raw.triangles.iter().enumerate().find(|(_, t)| t.iter().any(|&i| i as usize >= n))
    {
        return Err(EnvError::mesh(
            path,
            format!(
                "triangle {t} has vertex index {} but the file has {n} vertices",
                tri.iter().max().copied().unwrap_or(0)
            ),
        ));
    }
    if raw.triangles.is_empty() {
        return Err(EnvError::mesh(path, "the mesh has no triangles"));
    }
    if let Some(i) = raw.positions.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
        return Err(EnvError::mesh(
            path,
            format!("vertex {i} has a non-finite coordinate {:?}", raw.positions[i]),
        ));
    }
    Ok(())
}

/// Extent over the vertices that triangles use, per file axis, in file units.
fn used_extent(raw: &RawMesh) -> [f32; 3] {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for &i in raw.triangles.iter().flatten() {
        let p = raw.positions[i as usize];
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]]
}

/// Errors when the extent `ext` (`largest` its largest) in `unit` says the unit is wrong: wider
/// than [`MAX_EXTENT_M`] or smaller than 5 cm.
fn check_scale(
    path: &Path,
    ext: [f32; 3],
    largest: f32,
    up: UpAxis,
    unit: Unit,
) -> Result<(), EnvError> {
    let s = unit.scale();
    let horizontal = match up {
        UpAxis::Y => ext[0].max(ext[2]),
        UpAxis::Z => ext[0].max(ext[1]),
    } * s;
    if horizontal > MAX_EXTENT_M {
        return Err(EnvError::mesh(
            path,
            format!(
                "the scene is {:.1} km across with unit {}: the unit is wrong (try --unit mm or cm)",
                horizontal / 1000.0,
                unit
            ),
        ));
    }
    if largest * s < 0.05 {
        return Err(EnvError::mesh(
            path,
            format!(
                "the scene is {:.1} mm across with unit {}: the unit is wrong (try --unit m)",
                largest * s * 1000.0,
                unit
            ),
        ));
    }
    Ok(())
}

/// The up axis of a file when none is given: a Habitat stage config beside
/// it (`<stem>.stage_config.json` with `"up": [0, 0, 1]` or `[0, 1, 0]`),
/// else the format's convention.
fn detect_up(path: &Path, format: MeshFormat) -> Result<Choice<UpAxis>, EnvError> {
    let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or_default();
    let stage = path.with_file_name(format!("{stem}.stage_config.json"));
    if let Ok(text) = std::fs::read_to_string(&stage) {
        let v: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| EnvError::mesh(&stage, format!("not JSON: {e}")))?;
        if let Some(up) = v.get("up") {
            let up: Vec<f64> = serde_json::from_value(up.clone())
                .map_err(|_| EnvError::mesh(&stage, "`up` is not a list of 3 numbers"))?;
            let axis = match up.as_slice() {
                [x, y, z] if *x == 0.0 && *y == 0.0 && *z > 0.0 => UpAxis::Z,
                [x, y, z] if *x == 0.0 && *y > 0.0 && *z == 0.0 => UpAxis::Y,
                _ => {
                    return Err(EnvError::mesh(
                        &stage,
                        format!("`up` is {up:?}; only +y [0, 1, 0] and +z [0, 0, 1] are supported"),
                    ));
                }
            };
            let name = stage.file_name().and_then(|n| n.to_str()).unwrap_or_default();
            return Ok(Choice::Detected(axis, format!("{name} says up {up:?}")));
        }
    }
    let why = match format {
        MeshFormat::Gltf => "glTF 2.0 is y up by specification",
        MeshFormat::Obj => "the OBJ convention",
        MeshFormat::Ply => {
            "the convention of PLY scans (Matterport, Replica, Habitat's test meshes)"
        }
    };
    Ok(Choice::Detected(format.conventional_up(), why.to_string()))
}
