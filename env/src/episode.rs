//! Episode datasets in Habitat's PointNav layout (`.json.gz`), extended with
//! `humans` (waypoint routes and speed scales) and `robots` (the extra
//! robots of multi-robot episodes).
//!
//! Habitat is y-up: a Habitat position `(x, y, z)` is world `(x, −z)` on the
//! floor (height `y`), and a rotation by θ about Habitat's +y axis
//! (quaternion `[x, y, z, w]`) is world yaw θ + π/2, because Habitat agents
//! look along their −z. The conversion happens here and nowhere else.

mod generate;
mod read;

pub use generate::{
    DEFAULT_SETS, DefaultSet, GenerateConfig, generate, generate_on, generate_on_where,
};

use std::io::{Read, Write};
use std::path::Path;

use glam::Vec2;
use serde::{Deserialize, Serialize};

use crate::EnvError;
use crate::scene::SceneId;

/// One robot's task in an episode.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotTask {
    pub start: Vec2,
    /// World yaw, radians.
    pub yaw: f32,
    pub goal: Vec2,
    /// Geodesic start–goal distance, metres (SPL's `l`).
    pub geodesic: f32,
}

/// One human: a route of waypoints (start first), walked once to its last
/// waypoint (or in a loop with `humans.loop_routes`).
#[derive(Debug, Clone, PartialEq)]
pub struct HumanTask {
    pub route: Vec<Vec2>,
    pub speed_scale: f32,
}

/// One episode: K ≥ 1 robots (the first is Habitat's main agent) and humans.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub episode_id: String,
    pub scene: SceneId,
    pub robots: Vec<RobotTask>,
    pub humans: Vec<HumanTask>,
}

/// A list of episodes.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Dataset {
    pub episodes: Vec<Episode>,
    /// Episodes of the file that were left out, and why (e.g. a goal
    /// Habitat marked unreachable); whoever reads the file reports them.
    pub skipped: Vec<Skipped>,
}

/// An episode left out of a dataset.
#[derive(Debug, Clone, PartialEq)]
pub struct Skipped {
    pub episode_id: String,
    pub reason: String,
}

// ---- the file layout -------------------------------------------------------

/// Habitat's dataset object. Other top-level keys (Habitat's
/// `category_to_task_category_id`, provenance notes) are ignored, as
/// habitat-lab ignores them.
#[derive(Debug, Serialize, Deserialize)]
struct RawDataset {
    episodes: Vec<RawEpisode>,
}

#[derive(Debug, Serialize, Deserialize)]
struct RawGoal {
    position: [f32; 3],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    radius: Option<f32>,
}

/// An episode's `info`: the geodesic distance (`null`, `NaN`: unknown, then
/// measured on the scene; `Infinity`: unreachable, the episode is skipped)
/// and, in the files we write, our additions where habitat-lab's episode
/// schema allows free-form data.
#[derive(Debug, Default, Serialize, Deserialize)]
struct RawInfo {
    #[serde(default)]
    geodesic_distance: Option<f32>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    humans: Vec<RawHuman>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    robots: Vec<RawRobot>,
    /// Everything else in `info`: Falcon's humans (`human_num`,
    /// `human_{i}_waypoint_{j}_position`), Habitat's own notes.
    #[serde(flatten)]
    extra: serde_json::Map<String, serde_json::Value>,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawHuman {
    route: Vec<[f32; 3]>,
    speed_scale: f32,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRobot {
    start_position: [f32; 3],
    start_rotation: [f32; 4],
    goals: Vec<RawGoal>,
    info: RawInfo,
}

#[derive(Debug, Serialize, Deserialize)]
struct RawEpisode {
    episode_id: String,
    scene_id: String,
    start_position: [f32; 3],
    start_rotation: [f32; 4],
    goals: Vec<RawGoal>,
    info: RawInfo,
    /// Earlier versions wrote `humans` and `robots` here, which habitat-lab rejects; read, never written.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    humans: Vec<RawHuman>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    robots: Vec<RawRobot>,
}

/// Falcon's Social-HM3D / Social-MP3D humans, kept in `info`:
/// `human_num` and, per human `i`, `human_{i}_waypoint_{j}_position` for
/// j = 0 (the start), 1, 2 (the goals it walks to in turn; Falcon's
/// `socialnav_task.py` and `additional_action.py`). Waypoints are read for
/// as long as they are present. `human_{i}_waypoint_0_rotation` (a yaw) is
/// not needed: our humans face where they walk. `None` when the episode has
/// no `human_num`.
fn falcon_humans(
    info: &serde_json::Map<String, serde_json::Value>,
    at: &str,
) -> Result<Option<Vec<HumanTask>>, (String, String)> {
    let Some(n) = info.get("human_num") else { return Ok(None) };
    let field = |k: &str| format!("{at}.info.{k}");
    let n =
        n.as_u64().filter(|&n| n <= 64).ok_or_else(|| {
            (field("human_num"), format!("{n} is not a count of humans in 0..=64"))
        })? as usize;
    let mut humans = Vec::with_capacity(n);
    for i in 0..n {
        let mut route = Vec::new();
        for j in 0.. {
            let k = format!("human_{i}_waypoint_{j}_position");
            let Some(v) = info.get(&k) else { break };
            let p: [f32; 3] = serde_json::from_value(v.clone())
                .map_err(|_| (field(&k), format!("{v} is not [x, y, z]")))?;
            route.push(finite3(p, &k).map_err(|m| (field(&k), m.0))?);
        }
        if route.is_empty() {
            return Err((
                field(&format!("human_{i}_waypoint_0_position")),
                format!("human_num is {n} but human {i} has no start"),
            ));
        }
        humans.push(HumanTask { route, speed_scale: 1.0 });
    }
    Ok(Some(humans))
}

/// Python's `json` writes `NaN`, `Infinity` and `-Infinity`, which JSON does
/// not have: outside strings they become `null`, `1e308` and `-1e308` (read
/// into `f32` as unknown, +∞ and −∞).
fn python_json(text: &[u8]) -> std::borrow::Cow<'_, [u8]> {
    if !text.windows(3).any(|w| w == b"NaN" || w == b"Inf") {
        return std::borrow::Cow::Borrowed(text);
    }
    let mut out = Vec::with_capacity(text.len());
    let (mut i, mut in_str) = (0, false);
    while i < text.len() {
        let c = text[i];
        if in_str {
            out.push(c);
            if c == b'\\' && i + 1 < text.len() {
                out.push(text[i + 1]);
                i += 1;
            } else if c == b'"' {
                in_str = false;
            }
        } else if c == b'"' {
            in_str = true;
            out.push(c);
        } else if text[i..].starts_with(b"NaN") {
            out.extend_from_slice(b"null");
            i += 2;
        } else if text[i..].starts_with(b"-Infinity") {
            out.extend_from_slice(b"-1e308");
            i += 8;
        } else if text[i..].starts_with(b"Infinity") {
            out.extend_from_slice(b"1e308");
            i += 7;
        } else {
            out.push(c);
        }
        i += 1;
    }
    std::borrow::Cow::Owned(out)
}

/// World floor point → Habitat position (y up, height 0).
pub fn to_habitat(p: Vec2) -> [f32; 3] {
    to_habitat_at(p, 0.0)
}

/// World floor point at floor height `h` → Habitat position (y up).
pub fn to_habitat_at(p: Vec2, h: f32) -> [f32; 3] {
    [p.x, h, -p.y]
}

/// Starts of one scene file closer in height than this are on one level
/// (steps, ramps, a navmesh's snapping); farther apart, on different ones
/// (a bed top, another storey).
pub const LEVEL_GAP: f32 = 0.25;

/// The level keys of a scene file's episodes: start heights sorted and cut
/// where consecutive ones differ by more than [`LEVEL_GAP`]; each group's
/// median height names its level. Returns the key of each input height.
fn level_keys(heights: &[f32]) -> Vec<f32> {
    let mut order: Vec<usize> = (0..heights.len()).collect();
    order.sort_by(|&a, &b| heights[a].total_cmp(&heights[b]));
    let mut keys = vec![0.0; heights.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i + 1;
        while j < order.len() && heights[order[j]] - heights[order[j - 1]] <= LEVEL_GAP {
            j += 1;
        }
        let median = heights[order[(i + j) / 2]];
        for &k in &order[i..j] {
            keys[k] = median;
        }
        i = j;
    }
    keys
}

/// Habitat position → world floor point.
pub fn from_habitat(p: [f32; 3]) -> Vec2 {
    Vec2::new(p[0], -p[2])
}

/// World yaw → Habitat quaternion `[x, y, z, w]` about +y.
pub fn yaw_to_habitat(yaw: f32) -> [f32; 4] {
    // In f64 so a write–read round trip changes the yaw by at most an ulp or two.
    let theta = yaw as f64 - std::f64::consts::FRAC_PI_2;
    let (s, c) = (theta * 0.5).sin_cos();
    [0.0, s as f32, 0.0, c as f32]
}

/// A value of an episode file that cannot be used, and why (the caller
/// names the field).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct BadValue(pub String);

/// Habitat quaternion → world yaw, or why it is not a rotation about +y.
pub fn yaw_from_habitat(q: [f32; 4]) -> Result<f32, BadValue> {
    let n = q.iter().map(|v| v * v).sum::<f32>().sqrt();
    if !(0.99..=1.01).contains(&n) {
        return Err(BadValue(format!("quaternion {q:?} is not unit length (norm {n:.4})")));
    }
    if q[0].abs() > 1e-3 * n.max(1.0) + 1e-3 || q[2].abs() > 1e-3 * n.max(1.0) + 1e-3 {
        return Err(BadValue(format!(
            "quaternion {q:?} is not a rotation about the vertical (+y) axis"
        )));
    }
    let theta = 2.0 * (q[1] as f64).atan2(q[3] as f64);
    Ok(wrap_angle((theta + std::f64::consts::FRAC_PI_2) as f32))
}

/// Wraps an angle to (−π, π].
pub fn wrap_angle(a: f32) -> f32 {
    let t = std::f32::consts::TAU;
    let mut a = a % t;
    if a <= -std::f32::consts::PI {
        a += t;
    } else if a > std::f32::consts::PI {
        a -= t;
    }
    a
}

fn finite3(p: [f32; 3], field: &str) -> Result<Vec2, BadValue> {
    if p.iter().all(|v| v.is_finite()) {
        Ok(from_habitat(p))
    } else {
        Err(BadValue(format!("{field}: non-finite coordinate in {p:?}")))
    }
}

/// The longest geodesic an episode may store (metres): no indoor scene is wider.
pub const MAX_GEODESIC: f32 = 1000.0;

/// Why an episode cannot be read: a malformed field (the file is refused),
/// or an episode that is well-formed but cannot run (it is skipped).
enum RawError {
    Field(String, String),
    Skip(String),
}

fn robot_from_raw(
    start: [f32; 3],
    rot: [f32; 4],
    goals: &[RawGoal],
    info: &RawInfo,
    at: &str,
) -> Result<RobotTask, RawError> {
    let e = |f: &str, m: String| RawError::Field(format!("{at}.{f}"), m);
    let startv = finite3(start, "start_position").map_err(|m| e("start_position", m.0))?;
    let yaw = yaw_from_habitat(rot).map_err(|m| e("start_rotation", m.0))?;
    let goal = goals.first().ok_or_else(|| e("goals", "at least one goal is required".into()))?;
    let goalv = finite3(goal.position, "position").map_err(|m| e("goals[0].position", m.0))?;
    // Unknown (absent, null, NaN) reads as 0: the simulator measures it on the scene at reset.
    let g = info.geodesic_distance.filter(|g| !g.is_nan()).unwrap_or(0.0);
    if g == f32::INFINITY {
        return Err(RawError::Skip(format!(
            "{at}: the goal is unreachable (info.geodesic_distance is Infinity)"
        )));
    }
    if !(g.is_finite() && (0.0..=MAX_GEODESIC).contains(&g)) {
        return Err(e(
            "info.geodesic_distance",
            format!("{g} must be a distance in [0, {MAX_GEODESIC}] metres"),
        ));
    }
    Ok(RobotTask { start: startv, yaw, goal: goalv, geodesic: g })
}

impl Dataset {
    /// Parses a dataset from JSON text; `path` is only used in errors.
    pub fn from_json(text: &[u8], path: &Path) -> Result<Dataset, EnvError> {
        let err = |field: String, message: String| EnvError::Episode {
            path: path.to_path_buf(),
            field,
            message,
        };
        let text = python_json(text);
        let de = &mut serde_json::Deserializer::from_slice(&text);
        let raw: RawDataset = serde_path_to_error::deserialize(de).map_err(|e| {
            let field = e.path().to_string();
            err(if field == "." { "(document)".into() } else { field }, e.inner().to_string())
        })?;
        let mut episodes = Vec::with_capacity(raw.episodes.len());
        let mut heights = Vec::with_capacity(raw.episodes.len());
        let mut skipped = Vec::new();
        for (i, r) in raw.episodes.into_iter().enumerate() {
            let one = read::episode_from_raw(r, i).map_err(|(f, m)| err(f, m))?;
            match one.skip {
                Some(reason) => {
                    skipped.push(Skipped { episode_id: one.episode.episode_id, reason })
                }
                None => {
                    heights.push(one.height);
                    episodes.push(one.episode);
                }
            }
        }
        // A scene file's episodes run on the level of their start height (Habitat's y).
        read::assign_levels(&mut episodes, &heights);
        Ok(Dataset { episodes, skipped })
    }

    /// Reads a `.json.gz` (or plain `.json`) dataset.
    pub fn read(path: &Path) -> Result<Dataset, EnvError> {
        Dataset::read_limited(path, GenerateConfig::default().max_file_mib << 20)
    }

    /// [`Dataset::read`] with a limit on the file's size after decompression
    /// (`max_bytes`); only regular files are read. A file with no episodes
    /// next to a `content/` directory is a Habitat split in the per-scene
    /// layout (`val/val.json.gz` + `val/content/<scene>.json.gz`): the
    /// episodes of every `content/*.json.gz` (and `.json`), in file-name order.
    pub fn read_limited(path: &Path, max_bytes: u64) -> Result<Dataset, EnvError> {
        let d = Dataset::read_one(path, max_bytes)?;
        let content = path.parent().unwrap_or(Path::new(".")).join("content");
        if !d.episodes.is_empty() || !d.skipped.is_empty() || !content.is_dir() {
            return Ok(d);
        }
        let mut files: Vec<_> = std::fs::read_dir(&content)
            .map_err(|e| EnvError::io(&content, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.to_str().is_some_and(|s| s.ends_with(".json.gz") || s.ends_with(".json")))
            .collect();
        files.sort();
        let mut all = Dataset::default();
        for f in files {
            let part = Dataset::read_one(&f, max_bytes)?;
            all.episodes.extend(part.episodes);
            all.skipped.extend(part.skipped);
        }
        Ok(all)
    }

    fn read_one(path: &Path, max_bytes: u64) -> Result<Dataset, EnvError> {
        let too_big = || EnvError::Episode {
            path: path.to_path_buf(),
            field: "(file)".into(),
            message: format!(
                "larger than {} MiB after decompression (episodes.max_file_mib)",
                max_bytes >> 20
            ),
        };
        let meta = std::fs::metadata(path).map_err(|e| EnvError::io(path, e))?;
        if !meta.is_file() {
            return Err(EnvError::Episode {
                path: path.to_path_buf(),
                field: "(file)".into(),
                message: "not a regular file".into(),
            });
        }
        if meta.len() > max_bytes {
            return Err(too_big());
        }
        let bytes = std::fs::read(path).map_err(|e| EnvError::io(path, e))?;
        let text = if bytes.starts_with(&[0x1f, 0x8b]) {
            let mut out = Vec::new();
            flate2::read::GzDecoder::new(&bytes[..])
                .take(max_bytes + 1)
                .read_to_end(&mut out)
                .map_err(|e| EnvError::Episode {
                    path: path.to_path_buf(),
                    field: "(gzip stream)".into(),
                    message: format!("corrupt or truncated gzip data: {e}"),
                })?;
            if out.len() as u64 > max_bytes {
                return Err(too_big());
            }
            out
        } else {
            bytes
        };
        Dataset::from_json(&text, path)
    }

    /// The JSON text of the dataset (Habitat layout).
    pub fn to_json(&self) -> String {
        let raw = RawDataset {
            episodes: self
                .episodes
                .iter()
                .map(|e| {
                    let main = &e.robots[0];
                    // Habitat's y is the floor height: the level a file scene's episode runs on.
                    let h = e.scene.floor().unwrap_or(0.0);
                    let to_habitat = |p: Vec2| to_habitat_at(p, h);
                    RawEpisode {
                        episode_id: e.episode_id.clone(),
                        scene_id: e.scene.to_string(),
                        start_position: to_habitat(main.start),
                        start_rotation: yaw_to_habitat(main.yaw),
                        goals: vec![RawGoal { position: to_habitat(main.goal), radius: None }],
                        info: RawInfo {
                            geodesic_distance: Some(main.geodesic),
                            humans: e
                                .humans
                                .iter()
                                .map(|h| RawHuman {
                                    route: h.route.iter().map(|&p| to_habitat(p)).collect(),
                                    speed_scale: h.speed_scale,
                                })
                                .collect(),
                            robots: e.robots[1..]
                                .iter()
                                .map(|r| RawRobot {
                                    start_position: to_habitat(r.start),
                                    start_rotation: yaw_to_habitat(r.yaw),
                                    goals: vec![RawGoal {
                                        position: to_habitat(r.goal),
                                        radius: None,
                                    }],
                                    info: RawInfo {
                                        geodesic_distance: Some(r.geodesic),
                                        ..RawInfo::default()
                                    },
                                })
                                .collect(),
                            extra: Default::default(),
                        },
                        humans: Vec::new(),
                        robots: Vec::new(),
                    }
                })
                .collect(),
        };
        serde_json::to_string(&raw).unwrap_or_default()
    }

    /// Writes the dataset gzip-compressed, atomically (temp file, fsync, rename).
    pub fn write(&self, path: &Path) -> Result<(), EnvError> {
        let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::new(6));
        enc.write_all(self.to_json().as_bytes()).map_err(|e| EnvError::io(path, e))?;
        let bytes = enc.finish().map_err(|e| EnvError::io(path, e))?;
        crate::export::write_atomic(path, |w| w.write_all(&bytes))
    }
}

#[cfg(test)]
mod tests;
