//! Per-scene data built once and shared by every environment in the scene:
//! the scene, free-space masks for robots and humans, their navigable
//! components, exact collision geometry, ORCA obstacles and the renderer.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use glam::Vec2;

use crate::EnvError;
use crate::collide::StaticGeometry;
use crate::config::EnvConfig;
use crate::contour::obstacle_loops;
use crate::episode::{Dataset, Episode, Skipped};
use crate::geodesic::DistanceField;
use crate::grid::{FreeMask, Grid, NavMask};
use crate::mesh::floor::FloorMap;
use crate::mesh::{MeshOptions, Unit, UpAxis, resolve_scene_file};
use crate::orca::Obstacles;
use crate::plan::plan_path;
use crate::raycast::Bvh;
use crate::render::{Camera, DepthRenderer, MeshRenderer, SceneRenderer};
use crate::rosmap::RosMap;
use crate::scene::{FileScene, Room, Scene, SceneId};

fn camera_of(cfg: &EnvConfig) -> Camera {
    let d = &cfg.depth;
    Camera {
        resolution: d.resolution,
        hfov: d.hfov_degrees.to_radians(),
        height: d.height,
        max_depth: d.max_depth,
    }
}

/// Everything static about one scene for one configuration.
#[derive(Debug)]
pub struct SceneAssets {
    pub scene: Scene,
    /// Free space for the robot's centre (inflated by the robot radius).
    pub robot_free: FreeMask,
    /// The largest connected component of `robot_free`: where episodes start.
    pub robot_nav: NavMask,
    /// Free space and largest component for human centres.
    pub human_free: FreeMask,
    pub human_nav: NavMask,
    pub geometry: StaticGeometry,
    pub obstacles: Arc<Obstacles>,
    pub renderer: SceneRenderer,
    /// World height of the floor the robots stand on (0 for procedural scenes).
    pub floor_height: f32,
    /// Where the scene came from and how it was read (for logs).
    pub source: String,
    fields: Mutex<HashMap<(u32, u32), Arc<DistanceField>>>,
    paths: Mutex<HashMap<[u32; 4], Option<Path>>>,
}

/// A planned polyline, shared between the environments that walk it.
type Path = Arc<Vec<Vec2>>;

/// Bounds of the per-scene caches (fields are up to ~1 MB each).
const MAX_FIELDS: usize = 64;
const MAX_PATHS: usize = 8192;
/// ORCA's obstacle contours of grid scenes are simplified within this many cells.
const CONTOUR_TOLERANCE_CELLS: f32 = 1.0;

fn key(p: Vec2) -> (u32, u32) {
    (p.x.to_bits(), p.y.to_bits())
}

/// The static parts of a scene before the masks are drawn: how it is seen
/// and what ORCA's humans avoid.
struct Parts {
    renderer: SceneRenderer,
    obstacles: Vec<Vec<Vec2>>,
    grid: Grid,
    floor_height: f32,
    source: String,
}

impl SceneAssets {
    /// Builds the assets of `id`: a procedural scene, or a scene file
    /// resolved against `env.scenes.dir` (a mesh, an imported scene
    /// directory, a ROS map). Errors name the file and what is wrong.
    pub fn build(id: &SceneId, cfg: &EnvConfig) -> Result<SceneAssets, EnvError> {
        let camera = camera_of(cfg);
        match id {
            SceneId::Procedural(p) => {
                let scene = Scene::generate(*p);
                // ORCA wants obstacles counter-clockwise: prism footprints already are.
                let obstacles = scene.prisms.iter().map(|p| p.footprint.clone()).collect();
                let renderer = SceneRenderer::Prisms(DepthRenderer::new(&scene, camera));
                let grid = Grid::covering(scene.min, scene.max, cfg.grid_resolution);
                Ok(Self::assemble(
                    scene,
                    cfg,
                    Parts {
                        renderer,
                        obstacles,
                        grid,
                        floor_height: 0.0,
                        source: format!("procedural scene {p}"),
                    },
                ))
            }
            SceneId::File(f) => Self::of_file(id, f, cfg, camera),
        }
    }

    fn of_file(
        id: &SceneId,
        f: &FileScene,
        cfg: &EnvConfig,
        camera: Camera,
    ) -> Result<SceneAssets, EnvError> {
        let sc = &cfg.scenes;
        let aliases: Vec<(String, String)> =
            sc.aliases.iter().map(|(a, b)| (a.clone(), b.clone())).collect();
        let path = resolve_scene_file(&f.name, &sc.dir, &aliases)?;
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
        if ext == "yaml" || ext == "yml" {
            return Self::of_ros_map(id, &path, cfg, camera);
        }
        Self::of_mesh(id, f, &path, cfg, camera)
    }

    /// The assets of a ROS map (`path`, its `.yaml`): walls of
    /// `scenes.wall_height` on its occupied cells, on the map's own grid.
    fn of_ros_map(
        id: &SceneId,
        path: &std::path::Path,
        cfg: &EnvConfig,
        camera: Camera,
    ) -> Result<SceneAssets, EnvError> {
        let sc = &cfg.scenes;
        let map = RosMap::read(path)?;
        let (prisms, (min, max)) = map.prisms(sc.wall_height);
        let blocked = map.blocked();
        let obstacles =
            obstacle_loops(&map.grid, &blocked, CONTOUR_TOLERANCE_CELLS * map.grid.resolution);
        let scene = Scene {
            id: id.clone(),
            min,
            max,
            ceiling_height: sc.wall_height,
            prisms,
            rooms: vec![Room { min, max }],
            doors: vec![],
        };
        let renderer = SceneRenderer::Prisms(DepthRenderer::new(&scene, camera));
        let source = format!(
            "ROS map {} ({} × {} cells of {} m), walls {} m high",
            path.display(),
            map.grid.width,
            map.grid.height,
            map.grid.resolution,
            sc.wall_height
        );
        // The map's own cells: its resolution decides what is free.
        let grid = map.grid;
        Ok(Self::assemble(
            scene,
            cfg,
            Parts { renderer, obstacles, grid, floor_height: 0.0, source },
        ))
    }

    /// The assets of a mesh file or an imported scene directory (`path`):
    /// the floor level `f` asks for, rendered from the mesh.
    fn of_mesh(
        id: &SceneId,
        f: &FileScene,
        path: &std::path::Path,
        cfg: &EnvConfig,
        camera: Camera,
    ) -> Result<SceneAssets, EnvError> {
        let sc = &cfg.scenes;
        let (mesh, how) = if path.is_dir() {
            let m = crate::mesh::load(
                &path.join("mesh.ply"),
                &MeshOptions { up: Some(UpAxis::Z), unit: Some(Unit::M) },
            )?;
            (m.mesh, format!("imported scene {}", path.display()))
        } else {
            let m = crate::mesh::load(path, &sc.mesh_options()?)?;
            let how = m.describe();
            (m.mesh, how)
        };
        let bvh = Arc::new(Bvh::new(&mesh));
        let floor =
            FloorMap::new(path, &mesh, &bvh, &sc.nav_options(cfg.grid_resolution, f.floor()))?;
        let (min, max) = floor.grid.bounds();
        let top = bvh.bounds().1.z;
        let obstacles = obstacle_loops(
            &floor.grid,
            &floor.blocked,
            CONTOUR_TOLERANCE_CELLS * floor.grid.resolution,
        );
        let scene = Scene {
            id: id.clone(),
            min,
            max,
            ceiling_height: (top - floor.floor).max(camera.height + 0.01),
            prisms: floor.prisms(),
            rooms: vec![Room { min, max }],
            doors: vec![],
        };
        let level = &floor.levels[floor.chosen];
        let source = format!(
            "{how}; floor at {:.3} m ({:.1} m², level {} of {} by area)",
            floor.floor,
            level.area_m2,
            floor.chosen + 1,
            floor.levels.len(),
        );
        let renderer =
            SceneRenderer::Mesh(MeshRenderer::new(Arc::new(mesh), bvh, camera, floor.floor));
        Ok(Self::assemble(
            scene,
            cfg,
            Parts { renderer, obstacles, grid: floor.grid, floor_height: floor.floor, source },
        ))
    }

    /// The masks, components and collision geometry of `scene`'s prisms on `parts.grid`.
    fn assemble(scene: Scene, cfg: &EnvConfig, parts: Parts) -> SceneAssets {
        let bounds = (scene.min, scene.max);
        let robot_free = FreeMask::of_prisms(parts.grid, bounds, &scene.prisms, cfg.robot.radius);
        let human_free = FreeMask::of_prisms(parts.grid, bounds, &scene.prisms, cfg.humans.radius);
        let largest = |m: &FreeMask| {
            let comps = m.components();
            NavMask::from_cells(m.grid, comps.first().map(Vec::as_slice).unwrap_or(&[]))
        };
        let robot_nav = largest(&robot_free);
        let human_nav = largest(&human_free);
        let obstacles = Arc::new(Obstacles::new(&parts.obstacles));
        let geometry = StaticGeometry::new(&scene);
        SceneAssets {
            scene,
            robot_free,
            robot_nav,
            human_free,
            human_nav,
            geometry,
            obstacles,
            renderer: parts.renderer,
            floor_height: parts.floor_height,
            source: parts.source,
            fields: Mutex::new(HashMap::new()),
            paths: Mutex::new(HashMap::new()),
        }
    }

    /// Why `episode` cannot run in this scene (a start, goal or waypoint off
    /// the navigable floor), or `None` when it can: the test `Env::reset`
    /// applies, as a reason to skip an episode of a file.
    pub fn why_not_runnable(&self, episode: &Episode) -> Option<String> {
        let at = |p: Vec2| format!("({:.2}, {:.2})", p.x, p.y);
        // Rounded first, and + 0.0 turns a -0.0 into 0.0: a floor a hair below zero prints as 0.00.
        let level = if self.floor_height != 0.0 {
            format!(" at height {:.2} m", (self.floor_height * 100.0).round() / 100.0 + 0.0)
        } else {
            String::new()
        };
        for (k, r) in episode.robots.iter().enumerate() {
            for (what, p) in [("start", r.start), ("goal", r.goal)] {
                if !self.robot_nav.is_navigable(p) {
                    return Some(format!(
                        "robot {k}'s {what} {} is not on the navigable floor{level} for a robot of radius {} m",
                        at(p),
                        self.robot_free.radius
                    ));
                }
            }
        }
        for (k, h) in episode.humans.iter().enumerate() {
            if let Some(&w) = h.route.iter().find(|&&w| !self.human_free.is_free(w)) {
                return Some(format!(
                    "human {k}'s waypoint {} is not on the free floor{level}",
                    at(w)
                ));
            }
        }
        None
    }

    /// The robot's geodesic distance field to `goal` (cached; a pure
    /// function of the scene and the goal, so caching changes no result).
    pub fn goal_field(&self, goal: Vec2) -> Arc<DistanceField> {
        let k = key(goal);
        if let Some(f) = self.fields.lock().unwrap_or_else(|e| e.into_inner()).get(&k) {
            return f.clone();
        }
        let f = Arc::new(DistanceField::new(&self.robot_nav, goal));
        let mut map = self.fields.lock().unwrap_or_else(|e| e.into_inner());
        if map.len() >= MAX_FIELDS {
            map.clear();
        }
        map.entry(k).or_insert(f).clone()
    }

    /// A human's path from `from` to `to` over the human free space. Legs
    /// between route waypoints recur every lap and every time the episode is
    /// replayed, so with `cache` they are kept (a pure function of the scene
    /// and the end points, so caching changes no result); one-off re-plans
    /// from wherever a human stands pass `cache = false`.
    pub fn human_path(&self, from: Vec2, to: Vec2, cache: bool) -> Option<Arc<Vec<Vec2>>> {
        if !cache {
            return plan_path(&self.human_free, from, to).map(Arc::new);
        }
        let (a, b) = (key(from), key(to));
        let k = [a.0, a.1, b.0, b.1];
        if let Some(p) = self.paths.lock().unwrap_or_else(|e| e.into_inner()).get(&k) {
            return p.clone();
        }
        let p = plan_path(&self.human_free, from, to).map(Arc::new);
        let mut map = self.paths.lock().unwrap_or_else(|e| e.into_inner());
        if map.len() >= MAX_PATHS {
            map.clear();
        }
        map.entry(k).or_insert(p).clone()
    }
}

/// A thread-safe cache of [`SceneAssets`] by scene id (one configuration).
#[derive(Debug)]
pub struct AssetCache {
    cfg: EnvConfig,
    map: Mutex<HashMap<SceneId, Arc<SceneAssets>>>,
}

impl AssetCache {
    pub fn new(cfg: EnvConfig) -> AssetCache {
        AssetCache { cfg, map: Mutex::new(HashMap::new()) }
    }

    pub fn config(&self) -> &EnvConfig {
        &self.cfg
    }

    /// The assets of `id`, built on first use. Building happens outside the
    /// lock; two threads racing for the same scene build identical assets.
    /// Fails for a scene file that cannot be found or read.
    pub fn get(&self, id: &SceneId) -> Result<Arc<SceneAssets>, EnvError> {
        if let Some(a) = self.map.lock().unwrap_or_else(|e| e.into_inner()).get(id) {
            return Ok(a.clone());
        }
        let built = Arc::new(SceneAssets::build(id, &self.cfg)?);
        Ok(self
            .map
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .entry(id.clone())
            .or_insert(built)
            .clone())
    }

    /// `data` with the episodes that cannot run here moved to `skipped`,
    /// each with its reason: a start, goal or waypoint off the navigable
    /// floor of its level (Habitat's agent is thinner than ours, and a
    /// Habitat navmesh has islands, such as a bed top, that are not the
    /// level's main floor), or a level the scene file does not have. A
    /// scene file that cannot be found or read is an error.
    pub fn admit(&self, data: Dataset) -> Result<Dataset, EnvError> {
        let Dataset { episodes, mut skipped } = data;
        let mut keep = Vec::with_capacity(episodes.len());
        for e in episodes {
            let why = match self.get(&e.scene) {
                Ok(a) => a.why_not_runnable(&e),
                Err(EnvError::NoLevel { path, height, levels }) => Some(format!(
                    "{} has no walkable level at its start height {height:.2} m (levels at {levels})",
                    path.display()
                )),
                Err(err) => return Err(err),
            };
            match why {
                Some(reason) => skipped.push(Skipped { episode_id: e.episode_id, reason }),
                None => keep.push(e),
            }
        }
        Ok(Dataset { episodes: keep, skipped })
    }

    /// Build every scene of `data` and fill its caches with what the
    /// episodes' resets will ask for: each robot's goal field and each
    /// human's route legs. Caching is a pure function of the scene and the
    /// points, so this changes no result, only when the work is done (a long
    /// run reaches the same state after its first visit to every episode).
    /// Stops filling a scene's caches at their bounds.
    pub fn warm(&self, data: &crate::Dataset) -> Result<(), EnvError> {
        use rayon::prelude::*;
        let mut by_scene: HashMap<SceneId, Vec<&crate::Episode>> = HashMap::new();
        for e in &data.episodes {
            by_scene.entry(e.scene.clone()).or_default().push(e);
        }
        by_scene.into_par_iter().try_for_each(|(id, eps)| {
            let a = self.get(&id)?;
            let (mut goals, mut legs) = (0, 0);
            for e in eps {
                for r in &e.robots {
                    if goals < MAX_FIELDS {
                        a.goal_field(r.goal);
                        goals += 1;
                    }
                }
                for h in e.humans.iter().filter(|h| h.route.len() > 1) {
                    let n = h.route.len();
                    for i in 0..n {
                        if legs < MAX_PATHS {
                            a.human_path(h.route[i], h.route[(i + 1) % n], true);
                            legs += 1;
                        }
                    }
                }
            }
            Ok(())
        })
    }
}
