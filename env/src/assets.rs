//! Per-scene data built once and shared by every environment in the scene:
//! the scene, free-space masks for robots and humans, their navigable
//! components, exact collision geometry, ORCA obstacles and the renderer.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use glam::Vec2;

use crate::collide::StaticGeometry;
use crate::config::EnvConfig;
use crate::geodesic::DistanceField;
use crate::plan::plan_path;
use crate::grid::{FreeMask, NavMask};
use crate::orca::Obstacles;
use crate::render::{Camera, DepthRenderer};
use crate::scene::{Scene, SceneId};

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
    pub renderer: DepthRenderer,
    fields: Mutex<HashMap<(u32, u32), Arc<DistanceField>>>,
    paths: Mutex<HashMap<[u32; 4], Option<Path>>>,
}

/// A planned polyline, shared between the environments that walk it.
type Path = Arc<Vec<Vec2>>;

/// Bounds of the per-scene caches (fields are up to ~1 MB each).
const MAX_FIELDS: usize = 64;
const MAX_PATHS: usize = 8192;

fn key(p: Vec2) -> (u32, u32) {
    (p.x.to_bits(), p.y.to_bits())
}

impl SceneAssets {
    pub fn build(id: SceneId, cfg: &EnvConfig) -> SceneAssets {
        let scene = Scene::generate(id);
        let res = cfg.grid_resolution;
        let robot_free = FreeMask::new(&scene, res, cfg.robot.radius);
        let human_free = FreeMask::new(&scene, res, cfg.humans.radius);
        let largest = |m: &FreeMask| {
            let comps = m.components();
            NavMask::from_cells(m.grid, comps.first().map(Vec::as_slice).unwrap_or(&[]))
        };
        let robot_nav = largest(&robot_free);
        let human_nav = largest(&human_free);
        // ORCA wants obstacles counter-clockwise: prism footprints already are.
        let polys: Vec<Vec<Vec2>> = scene.prisms.iter().map(|p| p.footprint.clone()).collect();
        let obstacles = Arc::new(Obstacles::new(&polys));
        let d = &cfg.depth;
        let camera = Camera {
            resolution: d.resolution,
            hfov: d.hfov_degrees.to_radians(),
            height: d.height,
            max_depth: d.max_depth,
        };
        let renderer = DepthRenderer::new(&scene, camera);
        let geometry = StaticGeometry::new(&scene);
        SceneAssets {
            scene,
            robot_free,
            robot_nav,
            human_free,
            human_nav,
            geometry,
            obstacles,
            renderer,
            fields: Mutex::new(HashMap::new()),
            paths: Mutex::new(HashMap::new()),
        }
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
    pub fn get(&self, id: SceneId) -> Arc<SceneAssets> {
        if let Some(a) = self.map.lock().unwrap_or_else(|e| e.into_inner()).get(&id) {
            return a.clone();
        }
        let built = Arc::new(SceneAssets::build(id, &self.cfg));
        self.map.lock().unwrap_or_else(|e| e.into_inner()).entry(id).or_insert(built).clone()
    }

    /// Build every scene of `data` and fill its caches with what the
    /// episodes' resets will ask for: each robot's goal field and each
    /// human's route legs. Caching is a pure function of the scene and the
    /// points, so this changes no result, only when the work is done (a long
    /// run reaches the same state after its first visit to every episode).
    /// Stops filling a scene's caches at their bounds.
    pub fn warm(&self, data: &crate::Dataset) {
        use rayon::prelude::*;
        let mut by_scene: HashMap<SceneId, Vec<&crate::Episode>> = HashMap::new();
        for e in &data.episodes {
            by_scene.entry(e.scene).or_default().push(e);
        }
        by_scene.into_par_iter().for_each(|(id, eps)| {
            let a = self.get(id);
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
        });
    }
}
