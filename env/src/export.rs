//! Scene and sensor exporters (DESIGN §3, "Files"): a Wavefront OBJ mesh, a
//! ROS `map_server` occupancy map (`.pgm` + `.yaml`), and depth images as
//! `.npy` and `.png`. Every file is written atomically: a temporary file in
//! the same directory, fsync, rename — an error leaves no half-written file.

use std::fmt::Write as _;
use std::io::{self, Write};
use std::path::Path;

use glam::Vec2;

use crate::EnvError;
use crate::grid::Grid;
use crate::scene::{PrismKind, Scene};

/// A named group of triangles (vertices local to the group).
#[derive(Debug, Clone, Default)]
struct Group {
    name: &'static str,
    vertices: Vec<[f32; 3]>,
    triangles: Vec<[u32; 3]>,
}

impl Group {
    fn new(name: &'static str) -> Group {
        Group { name, ..Group::default() }
    }

    fn vertex(&mut self, x: f32, y: f32, z: f32) -> u32 {
        self.vertices.push([x, y, z]);
        (self.vertices.len() - 1) as u32
    }

    /// A closed prism over the CCW `footprint`, from z = 0 to `h`, every
    /// face wound counter-clockwise seen from outside.
    fn prism(&mut self, footprint: &[Vec2], h: f32) {
        let n = footprint.len() as u32;
        let b0 = self.vertices.len() as u32;
        for v in footprint {
            self.vertex(v.x, v.y, 0.0);
        }
        for v in footprint {
            self.vertex(v.x, v.y, h);
        }
        let (bot, top) = (|i: u32| b0 + i % n, |i: u32| b0 + n + i % n);
        for i in 0..n {
            self.triangles.push([bot(i), bot(i + 1), top(i + 1)]);
            self.triangles.push([bot(i), top(i + 1), top(i)]);
        }
        for i in 1..n.saturating_sub(1) {
            self.triangles.push([top(0), top(i), top(i + 1)]);
            self.triangles.push([bot(0), bot(i + 1), bot(i)]);
        }
    }

    /// The rectangle `[lo, hi]` at height `z`, facing up or down.
    fn quad(&mut self, lo: Vec2, hi: Vec2, z: f32, up: bool) {
        let a = self.vertex(lo.x, lo.y, z);
        let b = self.vertex(hi.x, lo.y, z);
        let c = self.vertex(hi.x, hi.y, z);
        let d = self.vertex(lo.x, hi.y, z);
        if up {
            self.triangles.extend([[a, b, c], [a, c, d]]);
        } else {
            self.triangles.extend([[a, c, b], [a, d, c]]);
        }
    }
}

/// The scene's surfaces by group: walls, furniture, floor (facing up) and
/// ceiling (facing down), both over `[scene.min, scene.max]`.
fn groups(scene: &Scene) -> [Group; 4] {
    let mut walls = Group::new("walls");
    let mut furniture = Group::new("furniture");
    for p in &scene.prisms {
        let g = if p.kind == PrismKind::Wall { &mut walls } else { &mut furniture };
        g.prism(&p.footprint, p.height.min(scene.ceiling_height));
    }
    let mut floor = Group::new("floor");
    floor.quad(scene.min, scene.max, 0.0, true);
    let mut ceiling = Group::new("ceiling");
    ceiling.quad(scene.min, scene.max, scene.ceiling_height, false);
    [walls, furniture, floor, ceiling]
}

/// All the scene's triangles (world frame, metres, z up) as one indexed
/// mesh: closed prisms with outward winding, then the floor and ceiling
/// quads. The same triangles as [`obj_string`].
pub fn scene_triangles(scene: &Scene) -> (Vec<[f32; 3]>, Vec<[u32; 3]>) {
    let mut vertices = Vec::new();
    let mut triangles = Vec::new();
    for g in groups(scene) {
        let base = vertices.len() as u32;
        vertices.extend_from_slice(&g.vertices);
        triangles.extend(g.triangles.iter().map(|t| t.map(|i| i + base)));
    }
    (vertices, triangles)
}

/// One part of a scene: its name, vertices and triangles.
pub type ScenePart = (&'static str, Vec<[f32; 3]>, Vec<[u32; 3]>);

/// The scene's triangles part by part (`walls`, `furniture`, `floor`,
/// `ceiling`), each an indexed mesh in the world frame: the triangles of
/// [`scene_triangles`], in the same order.
pub fn scene_parts(scene: &Scene) -> Vec<ScenePart> {
    groups(scene).into_iter().map(|g| (g.name, g.vertices, g.triangles)).collect()
}

/// The scene as Wavefront OBJ text (groups `walls`, `furniture`, `floor`,
/// `ceiling`; a header comment names the scene).
pub fn obj_string(scene: &Scene) -> String {
    let mut s = String::new();
    let (v, t) = scene_triangles(scene);
    let _ = writeln!(s, "# NavThinker scene {}", scene.id);
    let _ = writeln!(
        s,
        "# world frame: x, y on the floor, z up, metres; {} vertices, {} triangles",
        v.len(),
        t.len()
    );
    let mut base = 1u32;
    for g in groups(scene) {
        let _ = writeln!(s, "o {0}\ng {0}", g.name);
        for [x, y, z] in &g.vertices {
            let _ = writeln!(s, "v {x} {y} {z}");
        }
        for [a, b, c] in &g.triangles {
            let _ = writeln!(s, "f {} {} {}", a + base, b + base, c + base);
        }
        base += g.vertices.len() as u32;
    }
    s
}

/// Writes [`obj_string`] to `path` atomically.
pub fn write_obj(scene: &Scene, path: &Path) -> Result<(), EnvError> {
    let text = obj_string(scene);
    write_atomic(path, |w| w.write_all(text.as_bytes()))
}

/// Writes `mesh` (world frame) as a Wavefront OBJ atomically, `title` in its header comment.
pub fn write_mesh_obj(
    mesh: &crate::mesh::TriMesh,
    path: &Path,
    title: &str,
) -> Result<(), EnvError> {
    let mut s = String::with_capacity(mesh.vertices.len() * 32 + mesh.triangles.len() * 24);
    let _ = writeln!(s, "# NavThinker scene {}", title.replace('\n', " "));
    let _ = writeln!(
        s,
        "# world frame: x, y on the floor, z up, metres; {} vertices, {} triangles",
        mesh.vertices.len(),
        mesh.triangles.len()
    );
    for v in &mesh.vertices {
        let _ = writeln!(s, "v {} {} {}", v.x, v.y, v.z);
    }
    for [a, b, c] in &mesh.triangles {
        let _ = writeln!(s, "f {} {} {}", a + 1, b + 1, c + 1);
    }
    write_atomic(path, |w| w.write_all(s.as_bytes()))
}

/// The occupancy of `scene` on a grid covering its bounds: `true` where the
/// cell centre lies inside a prism footprint or outside the bounds.
pub fn occupancy(scene: &Scene, resolution: f32) -> (Grid, Vec<bool>) {
    let grid = Grid::covering(scene.min, scene.max, resolution);
    let mut occ: Vec<bool> = (0..grid.len())
        .map(|i| {
            let c = grid.center_of(i);
            c.cmplt(scene.min).any() || c.cmpgt(scene.max).any()
        })
        .collect();
    for p in &scene.prisms {
        let (lo, hi) = p.bbox();
        let lo = ((lo - grid.origin) / resolution).floor().max(Vec2::ZERO);
        let hi = ((hi - grid.origin) / resolution).ceil().max(Vec2::ZERO);
        for iy in lo.y as usize..(hi.y as usize).min(grid.height) {
            for ix in lo.x as usize..(hi.x as usize).min(grid.width) {
                let i = grid.index(ix, iy);
                if !occ[i] && p.contains(grid.center(ix, iy)) {
                    occ[i] = true;
                }
            }
        }
    }
    (grid, occ)
}

/// Writes a ROS `map_server` map: `yaml_path` and, next to it with the same
/// stem, a binary 8-bit PGM (occupied 0, free 254, row 0 = largest y).
/// `origin` is the lower-left pixel's corner, `scene.min`.
pub fn write_ros_map(scene: &Scene, yaml_path: &Path, resolution: f32) -> Result<(), EnvError> {
    if !(resolution > 0.0 && resolution.is_finite()) {
        return Err(EnvError::config("resolution", format!("{resolution} must be > 0")));
    }
    let (grid, occ) = occupancy(scene, resolution);
    write_ros_grid(&grid, &occ, yaml_path, &format!("NavThinker scene {}", scene.id))
}

/// Writes `occupied` on `grid` as a ROS `map_server` map: `yaml_path` and,
/// next to it with the same stem, a binary 8-bit PGM (occupied 0, free 254,
/// row 0 = largest y); `comment` heads both files.
pub fn write_ros_grid(
    grid: &Grid,
    occupied: &[bool],
    yaml_path: &Path,
    comment: &str,
) -> Result<(), EnvError> {
    let pgm_path = yaml_path.with_extension("pgm");
    let pgm_name = pgm_path
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| {
            EnvError::config(
                "yaml_path",
                format!("{} has no usable file name", yaml_path.display()),
            )
        })?
        .to_string();
    let mut pgm = format!("P5\n# {comment}\n{} {}\n255\n", grid.width, grid.height).into_bytes();
    for iy in (0..grid.height).rev() {
        pgm.extend(
            (0..grid.width).map(|ix| if occupied[grid.index(ix, iy)] { 0u8 } else { 254u8 }),
        );
    }
    write_atomic(&pgm_path, |w| w.write_all(&pgm))?;
    let yaml = format!(
        "# {comment}\nimage: {pgm_name}\nresolution: {}\norigin: [{}, {}, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\nmode: trinary\n",
        grid.resolution, grid.origin.x, grid.origin.y
    );
    write_atomic(yaml_path, |w| w.write_all(yaml.as_bytes()))
}

/// Writes an N×N depth image as `.npy` (float32 little-endian, C order,
/// shape `(N, N)`, row 0 = top), atomically.
pub fn write_depth_npy(path: &Path, depth: &[f32], n: usize) -> Result<(), EnvError> {
    check_len(path, depth, n)?;
    write_atomic(path, |w| {
        use npyz::WriterBuilder;
        let mut npy = npyz::WriteOptions::<f32>::new()
            .dtype(npyz::DType::Plain(little_f4()?))
            .shape(&[n as u64, n as u64])
            .writer(w)
            .begin_nd()?;
        npy.extend(depth.iter().copied())?;
        npy.finish()
    })
}

/// Writes an N×N depth image as a 16-bit grayscale PNG, atomically. Pixel
/// value = round(depth / max_depth · 65535): **near is dark**, `max_depth`
/// (and beyond) is white.
pub fn write_depth_png(
    path: &Path,
    depth: &[f32],
    n: usize,
    max_depth: f32,
) -> Result<(), EnvError> {
    check_len(path, depth, n)?;
    if !(max_depth > 0.0 && max_depth.is_finite()) {
        return Err(EnvError::config("max_depth", format!("{max_depth} must be > 0")));
    }
    let scaled: Vec<f32> = depth.iter().map(|&d| d / max_depth).collect();
    write_gray_png(path, &scaled, n, n, 1)
}

/// Write `values` in [0, 1] (row-major, `width × height`) as a 16-bit
/// grayscale PNG, each pixel repeated `scale × scale` times; atomically.
pub fn write_gray_png(
    path: &Path,
    values: &[f32],
    width: usize,
    height: usize,
    scale: usize,
) -> Result<(), EnvError> {
    use image::ImageEncoder;
    if width == 0 || height == 0 || values.len() != width * height {
        return Err(EnvError::config(
            "image",
            format!("{}: {} values for a {width}×{height} image", path.display(), values.len()),
        ));
    }
    let s = scale.max(1);
    let (w, h) = (width * s, height * s);
    let mut bytes = Vec::with_capacity(w * h * 2);
    for y in 0..h {
        for x in 0..w {
            let v = values[(y / s) * width + x / s].clamp(0.0, 1.0) * 65535.0;
            bytes.extend_from_slice(&(v.round() as u16).to_ne_bytes());
        }
    }
    let mut png = Vec::new();
    image::codecs::png::PngEncoder::new(&mut png)
        .write_image(&bytes, w as u32, h as u32, image::ExtendedColorType::L16)
        .map_err(|e| EnvError::io(path, io::Error::other(e)))?;
    write_atomic(path, |wr| wr.write_all(&png))
}

/// The explicit little-endian float32 type string `<f4`.
fn little_f4() -> io::Result<npyz::TypeStr> {
    "<f4".parse().map_err(|e| io::Error::new(io::ErrorKind::InvalidData, format!("{e:?}")))
}

fn check_len(path: &Path, depth: &[f32], n: usize) -> Result<(), EnvError> {
    if n == 0 || depth.len() != n * n {
        return Err(EnvError::config(
            "depth",
            format!("{}: {} values for a {n}×{n} image", path.display(), depth.len()),
        ));
    }
    Ok(())
}

/// Writes `path` through `body` atomically (the run files' one atomic
/// write: a temporary file, fsync, rename); on any error `path` is left
/// untouched.
pub fn write_atomic(
    path: &Path,
    body: impl FnOnce(&mut dyn Write) -> io::Result<()>,
) -> Result<(), EnvError> {
    navthinker_runfiles::write_atomic_with(path, body).map_err(|e| match e {
        navthinker_runfiles::RunsError::Io { path, source } => EnvError::Io { path, source },
        other => EnvError::Write(other),
    })
}
