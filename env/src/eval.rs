//! Evaluation of a controller on an episode dataset: every episode run to
//! its end, in parallel (results do not depend on the thread count), with
//! optional top-down pictures.

use std::path::Path;
use std::sync::Arc;

use glam::Vec2;
use image::{Rgb, RgbImage};
use rayon::prelude::*;

use crate::EnvError;
use crate::assets::AssetCache;
use crate::baselines::Agent;
use crate::episode::Dataset;
use crate::metrics::EpisodeRecord;
use crate::sim::{Action, Env, StepResult};

/// Positions over an episode, for pictures: `robots[k][t]`, `humans[i][t]`.
#[derive(Debug, Clone, Default)]
pub struct Tracks {
    pub robots: Vec<Vec<Vec2>>,
    pub humans: Vec<Vec<Vec2>>,
}

/// Runs one episode with `agent`; returns its record and tracks.
pub fn run_episode(env: &mut Env, agent: &mut dyn Agent, keep_tracks: bool) -> (EpisodeRecord, Tracks) {
    agent.reset(env);
    let k = env.robots().len();
    let mut tracks = Tracks::default();
    let snap = |env: &Env, t: &mut Tracks| {
        t.robots.resize(env.robots().len(), Vec::new());
        t.humans.resize(env.humans().len(), Vec::new());
        for (j, r) in env.robots().iter().enumerate() {
            t.robots[j].push(r.position);
        }
        for i in 0..env.humans().len() {
            t.humans[i].push(env.human_position(i));
        }
    };
    if keep_tracks {
        snap(env, &mut tracks);
    }
    let mut actions = vec![Action::Stop; k];
    let mut out = vec![StepResult::default(); k];
    while !env.done() {
        for (j, a) in actions.iter_mut().enumerate() {
            *a = if env.robots()[j].active { agent.act(env, j) } else { Action::Stop };
        }
        env.step(&actions, None, &mut out);
        if keep_tracks {
            snap(env, &mut tracks);
        }
    }
    (env.record(), tracks)
}

/// Evaluates the controller made by `make` on every episode of `data`.
/// Episodes whose starts are not navigable are errors naming the episode.
pub fn evaluate(
    assets: &AssetCache,
    data: &Dataset,
    make: &(dyn Fn() -> Box<dyn Agent> + Sync),
    viz: Option<&Path>,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<EpisodeRecord>, EnvError> {
    if let Some(dir) = viz {
        std::fs::create_dir_all(dir).map_err(|e| EnvError::io(dir, e))?;
    }
    let cfg = Arc::new(assets.config().clone());
    data.episodes
        .par_iter()
        .map(|ep| {
            let a = assets.get(ep.scene);
            let mut env = Env::new(cfg.clone(), a, ep.clone())?;
            let mut agent = make();
            let (rec, tracks) = run_episode(&mut env, agent.as_mut(), viz.is_some());
            if let Some(dir) = viz {
                let path = dir.join(format!("episode-{}.png", sanitize(&ep.episode_id)));
                top_down(&env, &tracks).save(&path).map_err(|e| EnvError::io(&path, std::io::Error::other(e)))?;
            }
            progress();
            Ok(rec)
        })
        .collect()
}

fn sanitize(s: &str) -> String {
    s.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' }).collect()
}

/// A top-down picture: free floor white, blocked grey, walls and furniture
/// dark, robot paths blue (each robot its own shade), human tracks red,
/// starts as squares, goals green with the success radius.
pub fn top_down(env: &Env, tracks: &Tracks) -> RgbImage {
    let a = env.assets();
    let g = &a.robot_free.grid;
    let (w, h) = (g.width as u32, g.height as u32);
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    let px = |p: Vec2| -> Option<(u32, u32)> {
        let (x, y) = g.cell(p)?;
        Some((x as u32, h - 1 - y as u32))
    };
    for i in 0..g.len() {
        let (x, y) = g.coords(i);
        let c = g.center(x, y);
        let col = if a.scene.prisms.iter().any(|p| p.contains(c)) {
            Rgb([60, 60, 60])
        } else if !a.robot_nav.nav[i] {
            Rgb([200, 200, 200])
        } else {
            continue;
        };
        img.put_pixel(x as u32, h - 1 - y as u32, col);
    }
    let mut dot = |img: &mut RgbImage, p: Vec2, r: i32, col: Rgb<u8>| {
        if let Some((x, y)) = px(p) {
            for dy in -r..=r {
                for dx in -r..=r {
                    let (xx, yy) = (x as i32 + dx, y as i32 + dy);
                    if xx >= 0 && yy >= 0 && (xx as u32) < w && (yy as u32) < h && dx * dx + dy * dy <= r * r {
                        img.put_pixel(xx as u32, yy as u32, col);
                    }
                }
            }
        }
    };
    let line = |img: &mut RgbImage, pts: &[Vec2], col: Rgb<u8>, dot: &mut dyn FnMut(&mut RgbImage, Vec2, i32, Rgb<u8>)| {
        for s in pts.windows(2) {
            let n = ((s[1] - s[0]).length() / (g.resolution * 0.5)).ceil().max(1.0) as usize;
            for j in 0..=n {
                dot(img, s[0].lerp(s[1], j as f32 / n as f32), 0, col);
            }
        }
    };
    for t in &tracks.humans {
        line(&mut img, t, Rgb([220, 40, 40]), &mut dot);
        if let Some(&p) = t.last() {
            dot(&mut img, p, (0.3 / g.resolution) as i32, Rgb([220, 40, 40]));
        }
    }
    let r_succ = (env.config().robot.success_distance / g.resolution) as i32;
    for (k, r) in env.robots().iter().enumerate() {
        let shade = [Rgb([30, 80, 230]), Rgb([0, 160, 200]), Rgb([120, 60, 200]), Rgb([0, 100, 120])][k % 4];
        dot(&mut img, r.goal, r_succ.max(2), Rgb([30, 170, 60]));
        if let Some(t) = tracks.robots.get(k) {
            line(&mut img, t, shade, &mut dot);
            if let Some(&s) = t.first() {
                dot(&mut img, s, 3, shade);
            }
        }
        dot(&mut img, r.position, (env.config().robot.radius / g.resolution) as i32, shade);
    }
    img
}
