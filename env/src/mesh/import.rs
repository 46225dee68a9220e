//! Imported scenes on disk: a mesh converted once to the world frame, with
//! its navigable floor, in a directory of plain files (`scene import`).
//!
//! * `scene.json`: what was imported and how: the source file, its format,
//!   the up axis and unit used (and why), the triangle count, the navigation
//!   settings, the chosen floor height and every level found.
//! * `mesh.ply`: the world-frame mesh (z up, metres), binary little-endian
//!   PLY, readable by any PLY reader.
//! * `floor.yaml` + `floor.pgm`: the chosen level's blocked cells as a ROS
//!   `map_server` map (occupied = blocked).
//!
//! The directory is written beside its final place and renamed into it, so
//! a failed import leaves nothing behind; an existing non-empty directory is
//! refused.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::floor::{FloorMap, NavOptions};
use super::{LoadedMesh, MeshOptions, TriMesh, Unit, UpAxis};
use crate::EnvError;
use crate::raycast::Bvh;
use crate::rosmap::RosMap;

/// The format tag of `scene.json`.
pub const FORMAT: &str = "navthinker-imported-scene/1";

/// `scene.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImportInfo {
    pub format: String,
    pub source: String,
    pub source_format: String,
    pub up: String,
    pub unit: String,
    pub triangles: usize,
    pub degenerate_dropped: usize,
    /// World bounds of the mesh, `[min, max]`.
    pub bounds: [[f32; 3]; 2],
    pub nav: NavInfo,
    /// Height of the chosen level's floor, metres.
    pub floor_height: f32,
    pub free_area_m2: f32,
    /// Every level found, largest first: `[area m², median height m]`.
    pub levels: Vec<[f32; 2]>,
}

/// The navigation settings the floor was found with.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NavInfo {
    pub resolution: f32,
    pub agent_height: f32,
    pub max_climb: f32,
    pub max_slope_degrees: f32,
}

/// An imported scene read back.
#[derive(Debug, Clone)]
pub struct ImportedScene {
    pub dir: PathBuf,
    pub info: ImportInfo,
    pub mesh: TriMesh,
    pub floor: RosMap,
}

/// Imports `mesh_path` into `out`: reads it, finds its floor, writes the three files.
pub fn import(
    mesh_path: &Path,
    opts: &MeshOptions,
    nav: &NavOptions,
    out: &Path,
) -> Result<(ImportInfo, LoadedMesh, FloorMap), EnvError> {
    if out.exists() && std::fs::read_dir(out).map_err(|e| EnvError::io(out, e))?.next().is_some() {
        return Err(EnvError::mesh(out, "the output directory exists and is not empty"));
    }
    let loaded = super::load(mesh_path, opts)?;
    let bvh = Bvh::new(&loaded.mesh);
    let floor = FloorMap::new(mesh_path, &loaded.mesh, &bvh, nav)?;
    let (lo, hi) = loaded.mesh.bounds().unwrap_or_default();
    let info = ImportInfo {
        format: FORMAT.into(),
        source: mesh_path.display().to_string(),
        source_format: loaded.format.name().into(),
        up: loaded.up.to_string(),
        unit: loaded.unit.to_string(),
        triangles: loaded.mesh.triangles.len(),
        degenerate_dropped: loaded.degenerate,
        bounds: [lo.to_array(), hi.to_array()],
        nav: NavInfo {
            resolution: nav.resolution,
            agent_height: nav.agent_height,
            max_climb: nav.max_climb,
            max_slope_degrees: nav.max_slope_degrees,
        },
        floor_height: floor.floor,
        free_area_m2: floor.free_cells() as f32 * nav.resolution * nav.resolution,
        levels: floor.levels.iter().map(|l| [l.area_m2, l.height]).collect(),
    };
    // Write next to the destination, then rename: all or nothing.
    let parent = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| EnvError::io(parent, e))?;
    let name = out
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| EnvError::mesh(out, "the output path has no directory name"))?;
    let tmp = parent.join(format!(".{name}.tmp{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let result = (|| {
        std::fs::create_dir_all(&tmp).map_err(|e| EnvError::io(&tmp, e))?;
        let json =
            serde_json::to_string_pretty(&info).map_err(|e| EnvError::mesh(&tmp, e.to_string()))?;
        crate::export::write_atomic(&tmp.join("scene.json"), |w| w.write_all(json.as_bytes()))?;
        write_ply(&tmp.join("mesh.ply"), &loaded.mesh)?;
        crate::export::write_ros_grid(
            &floor.grid,
            &floor.blocked,
            &tmp.join("floor.yaml"),
            &format!(
                "NavThinker imported scene: the floor of {} at {:.3} m",
                mesh_path.display(),
                floor.floor
            ),
        )?;
        if out.exists() {
            std::fs::remove_dir(out).map_err(|e| EnvError::io(out, e))?;
        }
        std::fs::rename(&tmp, out).map_err(|e| EnvError::io(out, e))
    })();
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result.map(|_| (info, loaded, floor))
}

impl ImportedScene {
    /// Reads a directory written by [`import`].
    pub fn read(dir: &Path) -> Result<ImportedScene, EnvError> {
        let jp = dir.join("scene.json");
        let text = std::fs::read_to_string(&jp).map_err(|e| EnvError::io(&jp, e))?;
        let info: ImportInfo = serde_json::from_str(&text)
            .map_err(|e| EnvError::mesh(&jp, format!("not an imported scene description: {e}")))?;
        if info.format != FORMAT {
            return Err(EnvError::mesh(
                &jp,
                format!("format `{}`, expected `{FORMAT}`", info.format),
            ));
        }
        let m = super::load(
            &dir.join("mesh.ply"),
            &MeshOptions { up: Some(UpAxis::Z), unit: Some(Unit::M) },
        )?;
        if m.mesh.triangles.len() != info.triangles {
            return Err(EnvError::mesh(
                dir.join("mesh.ply"),
                format!("{} triangles, scene.json says {}", m.mesh.triangles.len(), info.triangles),
            ));
        }
        let floor = RosMap::read(&dir.join("floor.yaml"))?;
        Ok(ImportedScene { dir: dir.to_path_buf(), info, mesh: m.mesh, floor })
    }
}

/// A binary little-endian PLY of the mesh's positions and triangles.
fn write_ply(path: &Path, mesh: &TriMesh) -> Result<(), EnvError> {
    crate::export::write_atomic(path, |w| {
        write!(
            w,
            "ply\nformat binary_little_endian 1.0\ncomment NavThinker world frame: z up, metres\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nelement face {}\nproperty list uchar uint vertex_indices\nend_header\n",
            mesh.vertices.len(),
            mesh.triangles.len()
        )?;
        for v in &mesh.vertices {
            for c in v.to_array() {
                w.write_all(&c.to_le_bytes())?;
            }
        }
        for t in &mesh.triangles {
            w.write_all(&[3u8])?;
            for i in t {
                w.write_all(&i.to_le_bytes())?;
            }
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    #[test]
    fn an_import_reads_back_as_written_and_refuses_to_overwrite() {
        // A 4 × 3 m room with a block in it, as an OBJ in millimetres, y up.
        let dir = std::env::temp_dir().join(format!("navthinker-import-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut obj = String::new();
        let mut vi = 0;
        let mut quad = |obj: &mut String, p: [Vec3; 4]| {
            for v in p {
                // World (x, y, z) written y up: file (x, z, −y), millimetres.
                obj.push_str(&format!("v {} {} {}\n", v.x * 1000.0, v.z * 1000.0, -v.y * 1000.0));
            }
            obj.push_str(&format!("f {} {} {} {}\n", vi + 1, vi + 2, vi + 3, vi + 4));
            vi += 4;
        };
        let v = Vec3::new;
        quad(&mut obj, [v(0.0, 0.0, 0.0), v(4.0, 0.0, 0.0), v(4.0, 3.0, 0.0), v(0.0, 3.0, 0.0)]);
        quad(&mut obj, [v(1.0, 1.0, 0.0), v(2.0, 1.0, 0.0), v(2.0, 1.0, 2.0), v(1.0, 1.0, 2.0)]);
        quad(&mut obj, [v(0.0, 0.0, 2.5), v(0.0, 3.0, 2.5), v(4.0, 3.0, 2.5), v(4.0, 0.0, 2.5)]);
        let src = dir.join("room.obj");
        std::fs::write(&src, obj).unwrap();
        let out = dir.join("imported");
        let (info, loaded, floor) =
            import(&src, &MeshOptions::default(), &NavOptions::default(), &out).unwrap();
        assert_eq!(
            (info.up.as_str(), info.unit.split(' ').next().unwrap()),
            (loaded.up.to_string().as_str(), "mm")
        );
        assert!(info.floor_height.abs() < 1e-4 && info.free_area_m2 > 8.0, "{info:?}");
        let back = ImportedScene::read(&out).unwrap();
        assert_eq!(back.info, info);
        assert_eq!(back.mesh.triangles, loaded.mesh.triangles);
        assert!(back.mesh.vertices.iter().zip(&loaded.mesh.vertices).all(|(a, b)| a == b));
        assert_eq!(back.floor.blocked(), floor.blocked);
        // A second import into the same directory is refused; nothing is left half-written.
        let e = import(&src, &MeshOptions::default(), &NavOptions::default(), &out)
            .unwrap_err()
            .to_string();
        assert!(e.contains("not empty"), "{e}");
        let e = import(
            &dir.join("missing.obj"),
            &MeshOptions::default(),
            &NavOptions::default(),
            &dir.join("other"),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("missing.obj"), "{e}");
        assert!(!dir.join("other").exists());
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 2, "only room.obj and imported/");
        std::fs::remove_dir_all(&dir).ok();
    }
}
