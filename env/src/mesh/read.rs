//! The three readers: file → positions and triangles in the file's frame.

use std::fs::File;
use std::io::BufReader;
use std::path::Path;

use base64::Engine;
use glam::{Mat4, Vec3};
use ply_rs_bw::{parser, ply};

use super::RawMesh;
use crate::EnvError;

/// glTF 2.0 (`.gltf` with external or data-URI buffers, or `.glb`): every
/// triangle primitive of the default scene (or of every scene when there
/// is none), with node transforms applied.
pub(crate) fn gltf(path: &Path) -> Result<RawMesh, EnvError> {
    let bytes = std::fs::read(path).map_err(|e| EnvError::io(path, e))?;
    let g = gltf::Gltf::from_slice_without_validation(&bytes)
        .map_err(|e| EnvError::mesh(path, format!("not a readable glTF file: {e}")))?;
    refuse_required_extensions(path, &g.document)?;
    let g = gltf::Gltf::from_slice(&bytes)
        .map_err(|e| EnvError::mesh(path, format!("invalid glTF: {e}")))?;
    // Buffer contents, by buffer index.
    let buffers = load_buffers(path, &g)?;
    let mut out = RawMesh { positions: Vec::new(), triangles: Vec::new() };
    let roots: Vec<gltf::Node> =
        match g.document.default_scene().or_else(|| g.document.scenes().next()) {
            Some(s) => s.nodes().collect(),
            None => g.document.nodes().collect(),
        };
    let mut stack: Vec<(gltf::Node, Mat4)> =
        roots.into_iter().map(|n| (n, Mat4::IDENTITY)).collect();
    let mut visited = 0usize;
    while let Some((node, parent)) = stack.pop() {
        visited += 1;
        if visited > 1_000_000 {
            return Err(EnvError::mesh(path, "the node hierarchy has a cycle"));
        }
        let m = parent * Mat4::from_cols_array_2d(&node.transform().matrix());
        if let Some(mesh) = node.mesh() {
            for (pi, prim) in mesh.primitives().enumerate() {
                append_primitive(path, &buffers, &mesh, pi, prim, m, &mut out)?;
            }
        }
        stack.extend(node.children().map(|c| (c, m)));
    }
    Ok(out)
}

/// Errors when the file requires a glTF extension (none is supported), with a hint for the
/// compressions that tools can undo.
fn refuse_required_extensions(path: &Path, document: &gltf::Document) -> Result<(), EnvError> {
    let required: Vec<&str> = document.extensions_required().collect();
    if let Some(ext) = required.first() {
        let hint = if *ext == "EXT_meshopt_compression" || *ext == "KHR_meshopt_compression" {
            " (decode it first, e.g. `gltfpack -i in.glb -o out.glb -noq` or `gltf-transform copy`)"
        } else if *ext == "KHR_draco_mesh_compression" {
            " (decompress it first, e.g. with `gltf-transform copy`)"
        } else {
            ""
        };
        return Err(EnvError::mesh(
            path,
            format!(
                "requires the glTF extension {ext}, which is not supported{hint}; required: {}",
                required.join(", ")
            ),
        ));
    }
    Ok(())
}

/// Every buffer's contents, by buffer index: the GLB binary chunk or the URI's bytes.
fn load_buffers(path: &Path, g: &gltf::Gltf) -> Result<Vec<Vec<u8>>, EnvError> {
    let mut buffers: Vec<Vec<u8>> = Vec::new();
    for b in g.document.buffers() {
        let data = match b.source() {
            gltf::buffer::Source::Bin => g.blob.clone().ok_or_else(|| {
                EnvError::mesh(path, "buffer 0 refers to a GLB binary chunk the file does not have")
            })?,
            gltf::buffer::Source::Uri(uri) => load_uri(path, uri)?,
        };
        if data.len() < b.length() {
            return Err(EnvError::mesh(
                path,
                format!(
                    "buffer {} holds {} bytes, the file declares {}",
                    b.index(),
                    data.len(),
                    b.length()
                ),
            ));
        }
        buffers.push(data);
    }
    Ok(buffers)
}

/// Appends primitive `pi` of `mesh` to `out`, transformed by `m`; skips points and lines.
fn append_primitive(
    path: &Path,
    buffers: &[Vec<u8>],
    mesh: &gltf::Mesh<'_>,
    pi: usize,
    prim: gltf::Primitive<'_>,
    m: Mat4,
    out: &mut RawMesh,
) -> Result<(), EnvError> {
    let mode = prim.mode();
    use gltf::mesh::Mode;
    if !matches!(mode, Mode::Triangles | Mode::TriangleStrip | Mode::TriangleFan) {
        return Ok(());
    }
    let reader = prim.reader(|b| buffers.get(b.index()).map(Vec::as_slice));
    let what = || format!("mesh {} primitive {pi}", mesh.index());
    let pos: Vec<[f32; 3]> = match reader.read_positions() {
        Some(p) => p.collect(),
        None => {
            return Err(EnvError::mesh(
                path,
                format!("{} has no float POSITION attribute", what()),
            ));
        }
    };
    let base = out.positions.len() as u32;
    out.positions.extend(pos.iter().map(|&p| m.transform_point3(Vec3::from(p)).to_array()));
    let idx: Vec<u32> = match reader.read_indices() {
        Some(i) => i.into_u32().collect(),
        None => (0..pos.len() as u32).collect(),
    };
    let tris = primitive_triangles(mode, &idx);
    if let Some(bad) = tris.iter().flatten().find(|&&i| i as usize >= pos.len()) {
        return Err(EnvError::mesh(
            path,
            format!("{} has index {bad} but {} vertices", what(), pos.len()),
        ));
    }
    // A mirroring transform flips the winding, which decides what faces up: undo it.
    let mirror = m.determinant() < 0.0;
    out.triangles.extend(tris.into_iter().map(|t| {
        if mirror { [t[0] + base, t[2] + base, t[1] + base] } else { t.map(|i| i + base) }
    }));
    Ok(())
}

/// The triangles of a triangle list, strip or fan (`mode`, any other than those a fan) of `idx`.
fn primitive_triangles(mode: gltf::mesh::Mode, idx: &[u32]) -> Vec<[u32; 3]> {
    use gltf::mesh::Mode;
    match mode {
        Mode::Triangles => idx.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
        Mode::TriangleStrip => (2..idx.len())
            .map(|i| {
                if i % 2 == 0 {
                    [idx[i - 2], idx[i - 1], idx[i]]
                } else {
                    [idx[i - 1], idx[i - 2], idx[i]]
                }
            })
            .collect(),
        _ => (2..idx.len()).map(|i| [idx[0], idx[i - 1], idx[i]]).collect(),
    }
}

fn load_uri(path: &Path, uri: &str) -> Result<Vec<u8>, EnvError> {
    if let Some(rest) = uri.strip_prefix("data:") {
        let Some((_, b64)) = rest.split_once(";base64,") else {
            return Err(EnvError::mesh(path, "a buffer's data URI is not base64"));
        };
        return base64::engine::general_purpose::STANDARD
            .decode(b64)
            .map_err(|e| EnvError::mesh(path, format!("a buffer's data URI: {e}")));
    }
    if uri.contains("://") {
        return Err(EnvError::mesh(
            path,
            format!("buffer URI `{uri}` is remote; only files beside the glTF are read"),
        ));
    }
    let file = path.parent().unwrap_or(Path::new(".")).join(uri.replace("%20", " "));
    std::fs::read(&file)
        .map_err(|e| EnvError::mesh(path, format!("buffer `{}`: {e}", file.display())))
}

/// A PLY vertex: its `x`, `y`, `z`.
#[derive(Default)]
struct PlyVertex([f32; 3]);

/// A PLY face: its vertex indices, and whether any was negative.
#[derive(Default)]
struct PlyFace(Vec<u32>, bool);

impl ply::PropertyAccess for PlyVertex {
    fn new() -> Self {
        PlyVertex::default()
    }
    fn set_property(&mut self, key: &str, property: ply::Property) -> ply::PropertyAccessResult {
        let k = match key {
            "x" => 0,
            "y" => 1,
            "z" => 2,
            _ => return ply::PropertyAccessResult::Ignored,
        };
        self.0[k] = match property {
            ply::Property::Float(v) => v,
            ply::Property::Double(v) => v as f32,
            ply::Property::Int(v) => v as f32,
            ply::Property::Short(v) => v as f32,
            _ => return ply::PropertyAccessResult::UnsupportedType,
        };
        ply::PropertyAccessResult::Set
    }
}

impl ply::PropertyAccess for PlyFace {
    fn new() -> Self {
        PlyFace::default()
    }
    fn set_property(&mut self, key: &str, property: ply::Property) -> ply::PropertyAccessResult {
        if key != "vertex_indices" && key != "vertex_index" {
            return ply::PropertyAccessResult::Ignored;
        }
        let neg = |v: &[i32]| v.iter().any(|&i| i < 0);
        match property {
            ply::Property::ListInt(v) => {
                self.1 |= neg(&v);
                self.0 = v.into_iter().map(|i| i as u32).collect()
            }
            ply::Property::ListUInt(v) => self.0 = v,
            ply::Property::ListUShort(v) => self.0 = v.into_iter().map(u32::from).collect(),
            ply::Property::ListShort(v) => {
                self.1 |= v.iter().any(|&i| i < 0);
                self.0 = v.into_iter().map(|i| i as u32).collect()
            }
            ply::Property::ListUChar(v) => self.0 = v.into_iter().map(u32::from).collect(),
            _ => return ply::PropertyAccessResult::UnsupportedType,
        }
        ply::PropertyAccessResult::Set
    }
}

/// PLY, ASCII or binary: the `vertex` element's `x`, `y`, `z` and the
/// `face` element's `vertex_indices` (or `vertex_index`) lists, polygons
/// split into fans. Other elements and properties are skipped.
pub(crate) fn ply(path: &Path) -> Result<RawMesh, EnvError> {
    let (verts, faces, has_xyz) = read_ply_elements(path)?;
    if !has_xyz {
        return Err(EnvError::mesh(path, "the PLY file has no `vertex` element with x, y, z"));
    }
    if faces.iter().any(|f| f.1) {
        return Err(EnvError::mesh(path, "a face has a negative vertex index"));
    }
    let mut triangles = Vec::with_capacity(faces.len());
    for f in &faces {
        for i in 2..f.0.len() {
            triangles.push([f.0[0], f.0[i - 1], f.0[i]]);
        }
    }
    Ok(RawMesh { positions: verts.into_iter().map(|v| v.0).collect(), triangles })
}

/// The PLY file's vertices and faces, and whether its `vertex` element has x, y and z.
fn read_ply_elements(path: &Path) -> Result<(Vec<PlyVertex>, Vec<PlyFace>, bool), EnvError> {
    let f = File::open(path).map_err(|e| EnvError::io(path, e))?;
    let mut r = parser::Reader::new(BufReader::new(f));
    let vp = parser::Parser::<PlyVertex>::new();
    let fp = parser::Parser::<PlyFace>::new();
    let bad = |e: parser::ParseError| EnvError::mesh(path, format!("not a readable PLY file: {e}"));
    let header = vp.read_header(&mut r).map_err(bad)?;
    let (mut verts, mut faces): (Vec<PlyVertex>, Vec<PlyFace>) = (Vec::new(), Vec::new());
    let mut has_xyz = false;
    for (name, element) in &header.elements {
        match name.as_str() {
            "vertex" => {
                has_xyz = ["x", "y", "z"].iter().all(|k| element.properties.contains_key(*k));
                verts = vp.read_payload_for_element(&mut r, element, &header).map_err(bad)?;
            }
            "face" => faces = fp.read_payload_for_element(&mut r, element, &header).map_err(bad)?,
            _ => {
                // Skip an element we do not use by reading it into the vertex type (it ignores unknown keys).
                let _ = vp.read_payload_for_element(&mut r, element, &header).map_err(bad)?;
            }
        }
    }
    Ok((verts, faces, has_xyz))
}

/// OBJ through `tobj` (faces triangulated; points, lines and materials ignored).
pub(crate) fn obj(path: &Path) -> Result<RawMesh, EnvError> {
    let opts = tobj::LoadOptions {
        triangulate: true,
        single_index: false,
        ignore_points: true,
        ignore_lines: true,
    };
    let f = File::open(path).map_err(|e| EnvError::io(path, e))?;
    let mut reader = BufReader::new(f);
    // Materials are not needed for geometry: every `mtllib` resolves to an empty set.
    let (models, _) = tobj::load_obj_buf(&mut reader, &opts, |_| Ok(Default::default()))
        .map_err(|e| EnvError::mesh(path, format!("not a readable OBJ file: {e}")))?;
    let mut out = RawMesh { positions: Vec::new(), triangles: Vec::new() };
    for m in models {
        let base = out.positions.len() as u32;
        let p = &m.mesh.positions;
        let n = p.len() / 3;
        out.positions.extend((0..n).map(|i| [p[3 * i], p[3 * i + 1], p[3 * i + 2]]));
        for c in m.mesh.indices.chunks_exact(3) {
            if c.iter().any(|&i| i as usize >= n) {
                return Err(EnvError::mesh(
                    path,
                    format!("object `{}` has an index beyond its {n} vertices", m.name),
                ));
            }
            out.triangles.push([c[0] + base, c[1] + base, c[2] + base]);
        }
    }
    Ok(out)
}
