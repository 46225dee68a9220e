//! The steps of [`Dataset::from_json`](super::Dataset::from_json) after
//! parsing: one raw episode into an [`Episode`], and the levels of the
//! scene-file episodes.

use super::{
    Episode, HumanTask, RawEpisode, RawError, RawHuman, RawInfo, RawRobot, RobotTask,
    falcon_humans, finite3, level_keys, robot_from_raw,
};
use crate::EnvError;
use crate::scene::SceneId;

/// One episode as read: its start height (Habitat's y) and, when it cannot
/// run, why it is skipped.
pub(super) struct ReadEpisode {
    pub(super) episode: Episode,
    pub(super) height: f32,
    pub(super) skip: Option<String>,
}

/// Reads episode `i` of the file; an error is the field and what is wrong.
pub(super) fn episode_from_raw(
    mut r: RawEpisode,
    i: usize,
) -> Result<ReadEpisode, (String, String)> {
    let at = format!("episodes[{i}]");
    let scene: SceneId =
        r.scene_id.parse().map_err(|e: EnvError| (format!("{at}.scene_id"), e.to_string()))?;
    // Our additions: in `info` (the files we write), or beside it (files of earlier versions).
    let (humans_raw, robots_raw) = if r.info.humans.is_empty() && r.info.robots.is_empty() {
        (std::mem::take(&mut r.humans), std::mem::take(&mut r.robots))
    } else {
        (std::mem::take(&mut r.info.humans), std::mem::take(&mut r.info.robots))
    };
    let (robots, mut skip) = robots_from_raw(&r, &robots_raw, &at)?;
    let humans = humans_from_raw(&humans_raw, &r.info, &at)?;
    if r.goals.len() > 1 {
        skip.get_or_insert(format!("{at}: {} goals; PointNav episodes here have one (the file's geodesic is to the nearest of them)", r.goals.len()));
    }
    let height = r.start_position[1];
    let episode = Episode { episode_id: r.episode_id, scene, robots, humans };
    Ok(ReadEpisode { episode, height, skip })
}

/// The main robot of `r` and the extra `robots_raw`, and the first reason
/// found to skip the episode.
fn robots_from_raw(
    r: &RawEpisode,
    robots_raw: &[RawRobot],
    at: &str,
) -> Result<(Vec<RobotTask>, Option<String>), (String, String)> {
    let mut robots = Vec::with_capacity(1 + robots_raw.len());
    let mut skip = None;
    let tasks =
        std::iter::once((at.to_string(), r.start_position, r.start_rotation, &r.goals, &r.info))
            .chain(robots_raw.iter().enumerate().map(|(k, rr)| {
                (
                    format!("{at}.robots[{k}]"),
                    rr.start_position,
                    rr.start_rotation,
                    &rr.goals,
                    &rr.info,
                )
            }));
    for (where_, start, rot, goals, info) in tasks {
        match robot_from_raw(start, rot, goals, info, &where_) {
            Ok(t) => robots.push(t),
            Err(RawError::Field(f, m)) => return Err((f, m)),
            Err(RawError::Skip(why)) => {
                skip.get_or_insert(why);
            }
        }
    }
    Ok((robots, skip))
}

/// The episode's humans: ours (`humans_raw`), or Falcon's in `info` when
/// there are none of ours.
fn humans_from_raw(
    humans_raw: &[RawHuman],
    info: &RawInfo,
    at: &str,
) -> Result<Vec<HumanTask>, (String, String)> {
    let falcon = if humans_raw.is_empty() { falcon_humans(&info.extra, at)? } else { None };
    let mut humans = falcon.unwrap_or_default();
    for (k, h) in humans_raw.iter().enumerate() {
        let at = format!("{at}.humans[{k}]");
        if h.route.is_empty() {
            return Err((format!("{at}.route"), "a route needs at least one waypoint".into()));
        }
        let route = h
            .route
            .iter()
            .enumerate()
            .map(|(j, p)| finite3(*p, "route").map_err(|m| (format!("{at}.route[{j}]"), m.0)))
            .collect::<Result<Vec<_>, _>>()?;
        if !(h.speed_scale.is_finite() && h.speed_scale > 0.0 && h.speed_scale < 10.0) {
            return Err((
                format!("{at}.speed_scale"),
                format!("{} must be in (0, 10)", h.speed_scale),
            ));
        }
        humans.push(HumanTask { route, speed_scale: h.speed_scale });
    }
    Ok(humans)
}

/// Puts each scene-file episode on the level of its start height
/// (`heights[k]` for `episodes[k]`).
pub(super) fn assign_levels(episodes: &mut [Episode], heights: &[f32]) {
    let mut by_file: std::collections::HashMap<String, Vec<usize>> = Default::default();
    for (k, e) in episodes.iter().enumerate() {
        if let SceneId::File(f) = &e.scene {
            by_file.entry(f.name.clone()).or_default().push(k);
        }
    }
    for (name, idx) in by_file {
        let keys = level_keys(&idx.iter().map(|&k| heights[k]).collect::<Vec<_>>());
        for (&k, h) in idx.iter().zip(keys) {
            episodes[k].scene = SceneId::file(name.clone(), Some(h));
        }
    }
}
