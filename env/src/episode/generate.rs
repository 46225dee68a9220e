//! Episode generation, seeded and deterministic: the same arguments give a
//! byte-identical file.

use glam::Vec2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::{Dataset, Episode, HumanTask, RobotTask};
use crate::EnvError;
use crate::assets::{AssetCache, SceneAssets};
use crate::geodesic::DistanceField;
use crate::grid::NavMask;
use crate::scene::{Family, SceneId, Split};

/// How episodes are drawn.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GenerateConfig {
    /// Scenes of the split that episodes are spread over (round robin).
    pub scenes: u32,
    /// Start–goal geodesic distance range, metres.
    pub min_geodesic: f32,
    pub max_geodesic: f32,
    /// Habitat's trivial-episode rule: pairs with geodesic/euclidean below
    /// this ratio are kept only with probability `trivial_keep`.
    pub min_ratio: f32,
    pub trivial_keep: f64,
    /// Humans per episode lie in `[lo, hi]`: uniform there when
    /// `human_area` is 0, otherwise by the scene's area.
    pub humans: [usize; 2],
    /// Square metres of the humans' navigable floor per human: an episode
    /// gets `area / human_area` humans, rounded up with probability equal to
    /// the fraction (so the mean is linear in the area), clamped to
    /// `humans`. 0: uniform in `humans`. Falcon populates its scenes "based
    /// on scene area size" (up to 6) without publishing the rule; this is
    /// ours, calibrated against the paper's A* and ORCA rows.
    pub human_area: f32,
    /// Agent slots an episode's robots and humans share (Falcon's task
    /// declares 7 agents: one robot and six humanoids): an episode with K
    /// robots has at most `agent_slots − K` humans. 0: no limit.
    pub agent_slots: usize,
    /// Waypoints per human route after its start (Social-HM3D: 2).
    pub waypoints: usize,
    /// Least distance between a human's start and any robot start, metres.
    pub human_clearance: f32,
    /// Largest episode file accepted, after decompression, in MiB (a gzip
    /// of a few MB can expand to GiB).
    pub max_file_mib: u64,
}

impl Default for GenerateConfig {
    fn default() -> Self {
        GenerateConfig {
            scenes: 10,
            min_geodesic: 1.0,
            max_geodesic: 15.0,
            min_ratio: 1.1,
            trivial_keep: 0.02,
            humans: [0, 6],
            human_area: 31.0,
            agent_slots: 7,
            waypoints: 2,
            human_clearance: 2.0,
            max_file_mib: 1024,
        }
    }
}

impl GenerateConfig {
    pub fn validate(&self) -> Result<(), EnvError> {
        let c = |ok: bool, f: &str, m: &str| if ok { Ok(()) } else { Err(EnvError::config(f, m)) };
        c(self.scenes >= 1, "episodes.scenes", "must be >= 1")?;
        c(
            self.min_geodesic > 0.0 && self.min_geodesic < self.max_geodesic,
            "episodes.min_geodesic",
            "need 0 < min_geodesic < max_geodesic",
        )?;
        c(self.humans[0] <= self.humans[1], "episodes.humans", "must be [lo, hi] with lo <= hi")?;
        c(
            self.human_area.is_finite() && (0.0..=100_000.0).contains(&self.human_area),
            "episodes.human_area",
            "must be in [0, 100000] m² (0: uniform count)",
        )?;
        c(self.agent_slots <= 1000, "episodes.agent_slots", "must be <= 1000 (0: no limit)")?;
        c((0.0..=1.0).contains(&self.trivial_keep), "episodes.trivial_keep", "must be in [0, 1]")?;
        c(
            (1..=65_536).contains(&self.max_file_mib),
            "episodes.max_file_mib",
            "must be in 1..=65536",
        )?;
        Ok(())
    }
}

fn random_cell(rng: &mut ChaCha8Rng, nav: &NavMask, cells: &[usize]) -> Vec2 {
    let i = cells[rng.random_range(0..cells.len())];
    // Jitter inside the cell so positions are not on a lattice.
    let r = nav.grid.resolution * 0.45;
    nav.grid.center_of(i) + Vec2::new(rng.random_range(-r..r), rng.random_range(-r..r))
}

/// Generates `count` episodes with `robots` robots each on scenes
/// `family/split/0..cfg.scenes`.
pub fn generate(
    assets: &AssetCache,
    family: Family,
    split: Split,
    count: usize,
    robots: usize,
    seed: u64,
    cfg: &GenerateConfig,
) -> Result<Dataset, EnvError> {
    cfg.validate()?;
    let scenes: Vec<SceneId> = (0..cfg.scenes).map(|i| SceneId::new(family, split, i)).collect();
    generate_on(assets, &scenes, count, robots, seed, cfg)
}

/// Generates `count` episodes with `robots` robots each, episode `k` in
/// `scenes[k % len]` (procedural scenes or scene files; `cfg.scenes` is not
/// used). A file scene's episodes name the level they were drawn on, so a
/// file read back runs on the same floor.
pub fn generate_on(
    assets: &AssetCache,
    scenes: &[SceneId],
    count: usize,
    robots: usize,
    seed: u64,
    cfg: &GenerateConfig,
) -> Result<Dataset, EnvError> {
    generate_on_where(assets, scenes, count, robots, seed, cfg, &|_| true)
}

/// The episodes of [`generate_on`] whose scene `keep` accepts, and only
/// those are drawn (a worker's shard): each episode is the same as in the
/// whole set (its own stream, its id), and so is their order.
pub fn generate_on_where(
    assets: &AssetCache,
    scenes: &[SceneId],
    count: usize,
    robots: usize,
    seed: u64,
    cfg: &GenerateConfig,
    keep: &dyn Fn(&SceneId) -> bool,
) -> Result<Dataset, EnvError> {
    check_request(assets, scenes, robots, cfg)?;
    let speed = assets.config().humans.speed_scale;
    let mut episodes = Vec::with_capacity(count);
    for k in 0..count {
        let id = &scenes[k % scenes.len()];
        if !keep(id) {
            continue;
        }
        let a = assets.get(id)?;
        // One stream per episode: episodes do not depend on each other.
        let mut rng =
            ChaCha8Rng::seed_from_u64(seed ^ (k as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15));
        let (tasks, humans) = draw_tasks(&mut rng, id, &a, robots, speed, cfg)?;
        let scene = recorded_scene(id, &a);
        episodes.push(Episode { episode_id: k.to_string(), scene, robots: tasks, humans });
    }
    Ok(Dataset { episodes, skipped: Vec::new() })
}

/// Refuses a request that cannot be drawn: a bad `cfg`, no scenes, no
/// robots, or more humans than the environment holds.
fn check_request(
    assets: &AssetCache,
    scenes: &[SceneId],
    robots: usize,
    cfg: &GenerateConfig,
) -> Result<(), EnvError> {
    cfg.validate()?;
    if scenes.is_empty() {
        return Err(EnvError::config("scenes", "at least one scene is needed"));
    }
    if robots == 0 {
        return Err(EnvError::config("robots", "must be >= 1"));
    }
    let max_h = assets.config().humans.max_count;
    if cfg.humans[1] > max_h {
        return Err(EnvError::config(
            "episodes.humans",
            format!("at most env.humans.max_count = {max_h}"),
        ));
    }
    Ok(())
}

/// The navigable cells of one mask, the floor that positions are drawn on.
struct Floor<'a> {
    nav: &'a NavMask,
    cells: &'a [usize],
}

/// Draws one episode's robot tasks and humans on scene `id` from `rng`.
fn draw_tasks(
    rng: &mut ChaCha8Rng,
    id: &SceneId,
    a: &SceneAssets,
    robots: usize,
    speed: [f32; 2],
    cfg: &GenerateConfig,
) -> Result<(Vec<RobotTask>, Vec<HumanTask>), EnvError> {
    let rcells: Vec<usize> = (0..a.robot_nav.nav.len()).filter(|&i| a.robot_nav.nav[i]).collect();
    let hcells: Vec<usize> = (0..a.human_nav.nav.len()).filter(|&i| a.human_nav.nav[i]).collect();
    if rcells.is_empty() || hcells.is_empty() {
        return Err(EnvError::config(
            "episodes.scenes",
            format!("scene {id} has no navigable floor"),
        ));
    }
    let robot_floor = Floor { nav: &a.robot_nav, cells: &rcells };
    let human_floor = Floor { nav: &a.human_nav, cells: &hcells };
    let tasks = draw_robots(rng, id, &robot_floor, robots, cfg)?;
    let n_humans = human_count(rng, &a.human_nav, robots, cfg);
    let humans = draw_humans(rng, &human_floor, &tasks, n_humans, speed, cfg);
    Ok((tasks, humans))
}

/// Draws `robots` start–goal pairs: starts and goals 1 m apart, the
/// geodesic in range, trivial pairs mostly rejected.
fn draw_robots(
    rng: &mut ChaCha8Rng,
    id: &SceneId,
    floor: &Floor<'_>,
    robots: usize,
    cfg: &GenerateConfig,
) -> Result<Vec<RobotTask>, EnvError> {
    let mut tasks: Vec<RobotTask> = Vec::with_capacity(robots);
    let mut tries = 0;
    while tasks.len() < robots {
        tries += 1;
        if tries > 200 * robots {
            return Err(EnvError::config(
                "episodes.max_geodesic",
                format!("no start/goal pair found in {id} for the geodesic range"),
            ));
        }
        let start = random_cell(rng, floor.nav, floor.cells);
        if tasks.iter().any(|t| (t.start - start).length() < 1.0) {
            continue;
        }
        let field = DistanceField::new(floor.nav, start);
        let mut found = None;
        for _ in 0..40 {
            let goal = random_cell(rng, floor.nav, floor.cells);
            let geo = field.distance(goal);
            let euc = (goal - start).length();
            if !(geo >= cfg.min_geodesic && geo <= cfg.max_geodesic) {
                continue;
            }
            if geo / euc.max(1e-6) < cfg.min_ratio && !rng.random_bool(cfg.trivial_keep) {
                continue;
            }
            if tasks.iter().any(|t| (t.goal - goal).length() < 1.0) {
                continue;
            }
            found = Some((goal, geo));
            break;
        }
        if let Some((goal, geodesic)) = found {
            let yaw = rng.random_range(-std::f32::consts::PI..std::f32::consts::PI);
            tasks.push(RobotTask { start, yaw, goal, geodesic });
        }
    }
    Ok(tasks)
}

/// How many humans an episode gets: by the humans' floor area (or uniform),
/// within `cfg.humans` and the agent slots the robots leave.
fn human_count(rng: &mut ChaCha8Rng, nav: &NavMask, robots: usize, cfg: &GenerateConfig) -> usize {
    let n_humans = if cfg.human_area > 0.0 {
        let area = nav.count() as f32 * nav.grid.resolution * nav.grid.resolution;
        let x = area / cfg.human_area;
        let n = x.floor() as usize + usize::from(rng.random_bool(f64::from(x.fract())));
        n.clamp(cfg.humans[0], cfg.humans[1])
    } else {
        rng.random_range(cfg.humans[0]..=cfg.humans[1])
    };
    if cfg.agent_slots > 0 {
        n_humans.min(cfg.agent_slots.saturating_sub(robots))
    } else {
        n_humans
    }
}

/// Draws up to `n_humans` human routes, starts clear of the robots' starts
/// and of each other.
fn draw_humans(
    rng: &mut ChaCha8Rng,
    floor: &Floor<'_>,
    tasks: &[RobotTask],
    n_humans: usize,
    speed: [f32; 2],
    cfg: &GenerateConfig,
) -> Vec<HumanTask> {
    let mut humans: Vec<HumanTask> = Vec::with_capacity(n_humans);
    let mut tries = 0;
    while humans.len() < n_humans && tries < 500 {
        tries += 1;
        let start = random_cell(rng, floor.nav, floor.cells);
        if tasks.iter().any(|t| (t.start - start).length() < cfg.human_clearance)
            || humans.iter().any(|h| (h.route[0] - start).length() < 1.0)
        {
            continue;
        }
        let mut route = vec![start];
        let mut draws = 0;
        while route.len() <= cfg.waypoints {
            let w = random_cell(rng, floor.nav, floor.cells);
            draws += 1;
            // Consecutive waypoints at least 2 m apart (any, in a floor too small for that).
            if draws > 1000 || route.last().is_some_and(|&l| (w - l).length() >= 2.0) {
                route.push(w);
            }
        }
        humans.push(HumanTask { route, speed_scale: rng.random_range(speed[0]..=speed[1]) });
    }
    humans
}

/// The scene an episode names: a file scene with the level it was drawn on.
fn recorded_scene(id: &SceneId, a: &SceneAssets) -> SceneId {
    match id {
        SceneId::File(f) if f.floor_mm.is_none() => {
            SceneId::file(f.name.clone(), Some(a.floor_height))
        }
        _ => id.clone(),
    }
}

/// A fixed default episode set, regenerated bit-identically from its seed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DefaultSet {
    pub name: &'static str,
    pub family: Family,
    pub split: Split,
    pub count: usize,
    pub robots: usize,
    pub scenes: u32,
    pub seed: u64,
}

/// The shipped default sets: `hm3d-like/train`, `hm3d-like/val` (300),
/// `mp3d-like/val` (300, zero-shot) and their 3-robot variants.
pub const DEFAULT_SETS: [DefaultSet; 6] = [
    DefaultSet {
        name: "hm3d-like/train",
        family: Family::Hm3dLike,
        split: Split::Train,
        count: 2000,
        robots: 1,
        scenes: 50,
        seed: 1,
    },
    DefaultSet {
        name: "hm3d-like/val",
        family: Family::Hm3dLike,
        split: Split::Val,
        count: 300,
        robots: 1,
        scenes: 10,
        seed: 2,
    },
    DefaultSet {
        name: "mp3d-like/val",
        family: Family::Mp3dLike,
        split: Split::Val,
        count: 300,
        robots: 1,
        scenes: 10,
        seed: 3,
    },
    DefaultSet {
        name: "hm3d-like/train-multi",
        family: Family::Hm3dLike,
        split: Split::Train,
        count: 1000,
        robots: 3,
        scenes: 50,
        seed: 4,
    },
    DefaultSet {
        name: "hm3d-like/val-multi",
        family: Family::Hm3dLike,
        split: Split::Val,
        count: 100,
        robots: 3,
        scenes: 10,
        seed: 5,
    },
    DefaultSet {
        name: "mp3d-like/val-multi",
        family: Family::Mp3dLike,
        split: Split::Val,
        count: 100,
        robots: 3,
        scenes: 10,
        seed: 6,
    },
];

impl DefaultSet {
    pub fn find(name: &str) -> Result<DefaultSet, EnvError> {
        DEFAULT_SETS.iter().copied().find(|d| d.name == name).ok_or_else(|| {
            let names: Vec<&str> = DEFAULT_SETS.iter().map(|d| d.name).collect();
            EnvError::config(
                "episodes",
                format!("unknown default set `{name}` (known: {})", names.join(", ")),
            )
        })
    }

    /// Generates the set with `cfg` (its `scenes` replaced by the set's).
    pub fn generate(&self, assets: &AssetCache, cfg: &GenerateConfig) -> Result<Dataset, EnvError> {
        self.generate_where(assets, cfg, &|_| true)
    }

    /// The episodes of [`DefaultSet::generate`] on the scenes `keep` accepts
    /// (see [`generate_on_where`]).
    pub fn generate_where(
        &self,
        assets: &AssetCache,
        cfg: &GenerateConfig,
        keep: &dyn Fn(&SceneId) -> bool,
    ) -> Result<Dataset, EnvError> {
        let cfg = GenerateConfig { scenes: self.scenes, ..cfg.clone() };
        let (n, r, seed) = (self.count, self.robots, self.seed);
        generate_on_where(assets, &self.scene_ids(), n, r, seed, &cfg, keep)
    }

    fn scene_ids(&self) -> Vec<SceneId> {
        (0..self.scenes).map(|i| SceneId::new(self.family, self.split, i)).collect()
    }

    /// How many of the set's episodes each scene holds, without drawing
    /// any: episode `k` is on scene `k mod scenes`.
    pub fn scene_counts(&self) -> Vec<(SceneId, usize)> {
        let ids = self.scene_ids();
        let n = ids.len().max(1);
        ids.into_iter()
            .enumerate()
            .map(|(i, id)| (id, self.count / n + usize::from(i < self.count % n)))
            .filter(|(_, c)| *c > 0)
            .collect()
    }
}
