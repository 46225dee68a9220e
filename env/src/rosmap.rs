//! ROS `map_server` occupancy maps in: a YAML description and its image
//! (PGM, binary `P5` or ASCII `P2`, or PNG), read as `map_server` reads
//! them, so a lab's own SLAM map can become a scene.
//!
//! The YAML is the flat `key: value` file `map_server` writes (`image`,
//! `resolution`, `origin: [x, y, yaw]`, `negate`, `occupied_thresh`,
//! `free_thresh`, `mode`); comments and quoted values are accepted. A pixel
//! of value `x` (of `max`) has occupancy `p = (max − x) / max` (or `x / max`
//! with `negate: 1`); in the default `trinary` mode it is occupied above
//! `occupied_thresh`, free below `free_thresh`, unknown between. Image row
//! 0 is the largest y; `origin` is the lower-left pixel's corner. A rotated
//! map (`yaw ≠ 0`) is refused.

use std::path::{Path, PathBuf};

use glam::Vec2;

use crate::EnvError;
use crate::grid::Grid;
use crate::scene::{Prism, PrismKind};

/// What a map cell holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cell {
    Free,
    Occupied,
    Unknown,
}

/// A map read from disk.
#[derive(Debug, Clone)]
pub struct RosMap {
    pub yaml: PathBuf,
    pub image: PathBuf,
    /// Cell `(ix, iy)` is the image pixel `(ix, height − 1 − iy)`.
    pub grid: Grid,
    pub cells: Vec<Cell>,
}

impl RosMap {
    /// Reads `yaml` and the image it names (relative to the YAML's directory).
    pub fn read(yaml: &Path) -> Result<RosMap, EnvError> {
        let text = std::fs::read_to_string(yaml).map_err(|e| EnvError::io(yaml, e))?;
        let desc = MapYaml::parse(yaml, &text)?;
        desc.validate(yaml)?;
        let image_path = yaml.parent().unwrap_or(Path::new(".")).join(&desc.image);
        let (w, h, max, px) = read_image(&image_path)
            .map_err(|m| EnvError::mesh(yaml, format!("image `{}`: {m}", image_path.display())))?;
        let grid = Grid {
            origin: Vec2::new(desc.origin[0] as f32, desc.origin[1] as f32),
            resolution: desc.resolution as f32,
            width: w,
            height: h,
        };
        let cells = desc.classify(w, h, max, &px);
        Ok(RosMap { yaml: yaml.to_path_buf(), image: image_path, grid, cells })
    }

    /// Blocked cells for navigation: occupied or unknown (a robot does not
    /// drive where the map has never seen).
    pub fn blocked(&self) -> Vec<bool> {
        self.cells.iter().map(|&c| c != Cell::Free).collect()
    }
}

impl RosMap {
    /// The blocked cells as prisms of `wall_height` (walls extruded from the
    /// map: a 2.5-D scene's static geometry), and the map's bounds.
    pub fn prisms(&self, wall_height: f32) -> (Vec<Prism>, (Vec2, Vec2)) {
        let g = &self.grid;
        let rects = crate::grid::cell_rectangles(g, &self.blocked());
        let prisms = rects
            .into_iter()
            .map(|(lo, hi)| Prism::aabb(lo, hi, wall_height, PrismKind::Wall))
            .collect();
        (prisms, g.bounds())
    }
}

/// The keys of a `map_server` YAML that matter here, with `map_server`'s defaults.
struct MapYaml {
    image: String,
    resolution: f64,
    origin: [f64; 3],
    negate: i64,
    occ_t: f64,
    free_t: f64,
    mode: String,
}

impl MapYaml {
    /// Parses the flat `key: value` text of `yaml`; errors on a malformed line or value, or a
    /// missing `image`, `resolution` or `origin`.
    fn parse(yaml: &Path, text: &str) -> Result<MapYaml, EnvError> {
        let bad = |m: String| EnvError::mesh(yaml, m);
        let mut image = None;
        let (mut resolution, mut origin) = (None, None);
        let (mut negate, mut occ_t, mut free_t, mut mode) =
            (0i64, 0.65f64, 0.196f64, "trinary".to_string());
        for (ln, raw) in text.lines().enumerate() {
            let line = raw.split('#').next().unwrap_or("").trim();
            if line.is_empty() {
                continue;
            }
            let Some((k, v)) = line.split_once(':') else {
                return Err(bad(format!("line {}: `{raw}` is not `key: value`", ln + 1)));
            };
            let v = v.trim().trim_matches(|c| c == '"' || c == '\'');
            let num = |what: &str| {
                v.parse::<f64>()
                    .map_err(|_| bad(format!("line {}: {what} `{v}` is not a number", ln + 1)))
            };
            match k.trim() {
                "image" => image = Some(v.to_string()),
                "resolution" => resolution = Some(num("resolution")?),
                "origin" => {
                    let inner = v.trim_start_matches('[').trim_end_matches(']');
                    let vals: Result<Vec<f64>, _> =
                        inner.split(',').map(|s| s.trim().parse::<f64>()).collect();
                    match vals {
                        Ok(v) if v.len() == 3 => origin = Some([v[0], v[1], v[2]]),
                        _ => {
                            return Err(bad(format!(
                                "line {}: origin `{v}` is not [x, y, yaw]",
                                ln + 1
                            )));
                        }
                    }
                }
                "negate" => negate = num("negate")? as i64,
                "occupied_thresh" => occ_t = num("occupied_thresh")?,
                "free_thresh" => free_t = num("free_thresh")?,
                "mode" => mode = v.to_string(),
                _ => {} // map_server ignores other keys too
            }
        }
        let image = image.ok_or_else(|| bad("no `image` key".into()))?;
        let resolution = resolution.ok_or_else(|| bad("no `resolution` key".into()))?;
        let origin = origin.ok_or_else(|| bad("no `origin` key".into()))?;
        Ok(MapYaml { image, resolution, origin, negate, occ_t, free_t, mode })
    }

    /// Errors (naming `yaml`) on a resolution, origin, threshold, mode or negate out of range.
    fn validate(&self, yaml: &Path) -> Result<(), EnvError> {
        let bad = |m: String| EnvError::mesh(yaml, m);
        let MapYaml { resolution, origin, negate, occ_t, free_t, .. } = *self;
        let mode = self.mode.as_str();
        if !(resolution > 0.0 && resolution.is_finite() && resolution < 10.0) {
            return Err(bad(format!(
                "resolution {resolution} must be in (0, 10) metres per pixel"
            )));
        }
        if origin.iter().any(|v| !v.is_finite()) {
            return Err(bad(format!("origin {origin:?} is not finite")));
        }
        if origin[2].abs() > 1e-9 {
            return Err(bad(format!(
                "origin yaw {} ≠ 0: rotated maps are not supported (re-save the map unrotated)",
                origin[2]
            )));
        }
        if !(0.0..=1.0).contains(&free_t) || !(0.0..=1.0).contains(&occ_t) || free_t > occ_t {
            return Err(bad(format!(
                "thresholds free {free_t} / occupied {occ_t} must satisfy 0 ≤ free ≤ occupied ≤ 1"
            )));
        }
        if mode != "trinary" && mode != "scale" && mode != "raw" {
            return Err(bad(format!("mode `{mode}` is not trinary, scale or raw")));
        }
        if negate != 0 && negate != 1 {
            return Err(bad(format!("negate {negate} must be 0 or 1")));
        }
        Ok(())
    }

    /// The cells of a `w × h` image `px` (row 0 on top, values of `max`), y flipped so that
    /// row 0 of the cells is the bottom.
    fn classify(&self, w: usize, h: usize, max: f64, px: &[u16]) -> Vec<Cell> {
        let (negate, occ_t, free_t) = (self.negate, self.occ_t, self.free_t);
        let mut cells = vec![Cell::Unknown; w * h];
        for row in 0..h {
            for ix in 0..w {
                let x = px[row * w + ix] as f64;
                let cell = if self.mode == "raw" {
                    // Raw values: 0 free, 100 occupied (as map_server's raw mode keeps them), others unknown.
                    match px[row * w + ix] {
                        0 => Cell::Free,
                        100 => Cell::Occupied,
                        _ => Cell::Unknown,
                    }
                } else {
                    let p = if negate == 1 { x / max } else { (max - x) / max };
                    if p > occ_t {
                        Cell::Occupied
                    } else if p < free_t {
                        Cell::Free
                    } else {
                        Cell::Unknown
                    }
                };
                cells[(h - 1 - row) * w + ix] = cell;
            }
        }
        cells
    }
}

/// Width, height, max value and row-major pixels (row 0 on top).
fn read_image(path: &Path) -> Result<(usize, usize, f64, Vec<u16>), String> {
    let bytes = std::fs::read(path).map_err(|e| e.to_string())?;
    if bytes.starts_with(b"P5") || bytes.starts_with(b"P2") {
        return read_pgm(&bytes);
    }
    if bytes.starts_with(&[0x89, b'P', b'N', b'G']) {
        let img = image::load_from_memory(&bytes)
            .map_err(|e| format!("not a readable PNG: {e}"))?
            .into_luma16();
        let (w, h) = (img.width() as usize, img.height() as usize);
        // 16-bit luma of an 8-bit image is value · 257: keep the scale, max 65535.
        return Ok((w, h, 65535.0, img.into_raw()));
    }
    Err("not a PGM (P5, P2) or PNG image".into())
}

fn read_pgm(bytes: &[u8]) -> Result<(usize, usize, f64, Vec<u16>), String> {
    // Header: magic, width, height, maxval, separated by whitespace, `#` comments to end of line.
    let mut pos = 2;
    let mut fields = Vec::new();
    while fields.len() < 3 {
        while pos < bytes.len() && (bytes[pos].is_ascii_whitespace() || bytes[pos] == b'#') {
            if bytes[pos] == b'#' {
                while pos < bytes.len() && bytes[pos] != b'\n' {
                    pos += 1;
                }
            } else {
                pos += 1;
            }
        }
        let start = pos;
        while pos < bytes.len() && bytes[pos].is_ascii_digit() {
            pos += 1;
        }
        if start == pos {
            return Err("truncated or malformed PGM header".into());
        }
        let v: usize = std::str::from_utf8(&bytes[start..pos])
            .ok()
            .and_then(|s| s.parse().ok())
            .ok_or("a PGM header number is too large")?;
        fields.push(v);
    }
    let (w, h, max) = (fields[0], fields[1], fields[2]);
    if w == 0 || h == 0 || w.saturating_mul(h) > 400_000_000 {
        return Err(format!("PGM size {w} × {h} is empty or too large"));
    }
    if max == 0 || max > 65535 {
        return Err(format!("PGM maxval {max} must be in 1..=65535"));
    }
    let n = w * h;
    let px: Vec<u16> = if bytes.starts_with(b"P5") {
        pos += 1; // the single whitespace after maxval
        let wide = max > 255;
        let need = n * if wide { 2 } else { 1 };
        let data = bytes.get(pos..pos + need).ok_or_else(|| {
            format!(
                "PGM data holds {} bytes, {w} × {h} needs {need}",
                bytes.len().saturating_sub(pos)
            )
        })?;
        if wide {
            data.chunks_exact(2).map(|c| u16::from_be_bytes([c[0], c[1]])).collect()
        } else {
            data.iter().map(|&b| b as u16).collect()
        }
    } else {
        let text = std::str::from_utf8(&bytes[pos..]).map_err(|_| "ASCII PGM data is not text")?;
        let v: Result<Vec<u16>, _> =
            text.split_ascii_whitespace().take(n).map(|s| s.parse::<u16>()).collect();
        let v = v.map_err(|_| "ASCII PGM data has a value that is not a number")?;
        if v.len() < n {
            return Err(format!("ASCII PGM has {} values, {w} × {h} needs {n}", v.len()));
        }
        v
    };
    if let Some(bad) = px.iter().find(|&&p| p as usize > max) {
        return Err(format!("PGM value {bad} exceeds maxval {max}"));
    }
    Ok((w, h, max as f64, px))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::export::{occupancy, write_ros_map};
    use crate::scene::{Family, ProceduralId, Scene, Split};

    fn tmp(name: &str) -> PathBuf {
        let d =
            std::env::temp_dir().join(format!("navthinker-rosmap-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn our_exported_maps_read_back_cell_for_cell() {
        let scene =
            Scene::generate(ProceduralId { family: Family::Hm3dLike, split: Split::Val, index: 3 });
        let dir = tmp("export");
        let yaml = dir.join("map.yaml");
        write_ros_map(&scene, &yaml, 0.05).unwrap();
        let m = RosMap::read(&yaml).unwrap();
        let (grid, occ) = occupancy(&scene, 0.05);
        assert_eq!((m.grid.width, m.grid.height), (grid.width, grid.height));
        assert!((m.grid.origin - grid.origin).abs().max_element() < 1e-5);
        let blocked = m.blocked();
        assert_eq!(blocked, occ);
        assert!(m.cells.iter().all(|&c| c != Cell::Unknown));
        // Extruded, the map's walls cover exactly its blocked cells.
        let (prisms, _) = m.prisms(2.5);
        for (i, &b) in blocked.iter().enumerate() {
            let c = m.grid.center_of(i);
            assert_eq!(prisms.iter().any(|p| p.contains(c)), b, "cell {i}");
        }
        assert!(prisms.iter().all(|p| p.height == 2.5));
        std::fs::remove_dir_all(dir).ok();
    }

    #[test]
    fn hand_written_maps_follow_map_server_rules() {
        let dir = tmp("hand");
        // 3 × 2 ASCII PGM: top row 0 (occupied) 128 (unknown) 255 (free); bottom row free, free, occupied.
        std::fs::write(
            dir.join("lab map.pgm"),
            "P2\n# a comment\n3 2\n255\n0 128 255\n255 254 0\n",
        )
        .unwrap();
        std::fs::write(dir.join("lab.yaml"), "image: \"lab map.pgm\"  # quoted, with a space\nresolution: 0.5\norigin: [-1.0, 2.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\nextra_key: ignored\n").unwrap();
        let m = RosMap::read(&dir.join("lab.yaml")).unwrap();
        assert_eq!(m.grid.origin, Vec2::new(-1.0, 2.0));
        // Row 0 of the image is the top (largest y): cell row 1.
        assert_eq!(m.cells[3..6], [Cell::Occupied, Cell::Unknown, Cell::Free]);
        assert_eq!(m.cells[0..3], [Cell::Free, Cell::Free, Cell::Occupied]);
        // negate flips the meaning of the values.
        std::fs::write(
            dir.join("neg.yaml"),
            "image: lab map.pgm\nresolution: 0.5\norigin: [0, 0, 0]\nnegate: 1\n",
        )
        .unwrap();
        let n = RosMap::read(&dir.join("neg.yaml")).unwrap();
        assert_eq!(n.cells[3], Cell::Free);
        std::fs::remove_dir_all(dir).ok();
    }

    #[test]
    fn bad_maps_are_refused_by_name() {
        let dir = tmp("bad");
        let check = |yaml: &str, want: &str| {
            let p = dir.join("m.yaml");
            std::fs::write(&p, yaml).unwrap();
            let e = RosMap::read(&p).unwrap_err().to_string();
            assert!(e.contains("m.yaml") && e.contains(want), "{e}");
        };
        check("image: missing.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n", "missing.pgm");
        check("resolution: 0.05\norigin: [0, 0, 0]\n", "no `image`");
        check("image: a.pgm\nresolution: -1\norigin: [0, 0, 0]\n", "resolution");
        check("image: a.pgm\nresolution: 0.05\norigin: [0, 0, 0.5]\n", "rotated");
        check("image: a.pgm\nresolution: 0.05\norigin: [0, 0]\n", "origin");
        std::fs::write(dir.join("t.pgm"), b"P5\n4 4\n255\n\x00\x00").unwrap();
        check("image: t.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n", "needs 16");
        std::fs::write(dir.join("x.pgm"), b"GIF89a").unwrap();
        check("image: x.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n", "not a PGM");
        std::fs::remove_dir_all(dir).ok();
    }
}
