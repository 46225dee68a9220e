//! What an evaluation records of each episode, as Falcon defines its
//! metrics (the aggregates are `navthinker_env::Summary`): the records of
//! `navthinker eval`'s files, of `metrics.mcap`'s `/train/episodes` and of
//! the coordinator protocol, one type for all three.

use serde::{Deserialize, Serialize};

/// One robot's result in one episode. Also the coordinator protocol's
/// `RobotRecord` (a prost derive: the same type on the wire, in the files
/// and in memory).
#[derive(Clone, PartialEq, Serialize, Deserialize, prost::Message)]
pub struct RobotRecord {
    #[prost(bool, tag = "1")]
    pub success: bool,
    #[prost(float, tag = "2")]
    pub spl: f32,
    #[prost(float, tag = "3")]
    pub psc: f32,
    #[prost(bool, tag = "4")]
    pub h_coll: bool,
    #[prost(uint32, tag = "5")]
    pub steps: u32,
    #[prost(float, tag = "6")]
    pub path_length: f32,
    #[prost(float, tag = "7")]
    pub geodesic: f32,
    #[prost(uint32, tag = "8")]
    pub scene_collisions: u32,
    /// Infinite when the episode has no humans (JSON writes it as `null`, which reads back as infinity).
    #[serde(deserialize_with = "infinite_if_null")]
    #[prost(float, tag = "9")]
    pub min_human_distance: f32,
    #[prost(string, tag = "10")]
    pub outcome: String,
}

/// JSON's `null` (how serde_json writes an infinite distance) as infinity.
fn infinite_if_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f32, D::Error> {
    Ok(Option::<f32>::deserialize(d)?.unwrap_or(f32::INFINITY))
}

/// One episode's result, a record per robot. Also the coordinator
/// protocol's `EpisodeRecord` (see [`RobotRecord`]).
#[derive(Clone, PartialEq, Serialize, Deserialize, prost::Message)]
pub struct EpisodeRecord {
    #[prost(string, tag = "1")]
    pub episode_id: String,
    #[prost(string, tag = "2")]
    pub scene_id: String,
    #[prost(uint64, tag = "3")]
    pub humans: u64,
    #[prost(message, repeated, tag = "4")]
    pub robots: Vec<RobotRecord>,
}

impl EpisodeRecord {
    pub fn team_success(&self) -> bool {
        self.robots.iter().all(|r| r.success)
    }
    pub fn team_spl(&self) -> f32 {
        if self.team_success() && !self.robots.is_empty() {
            self.robots.iter().map(|r| r.spl).sum::<f32>() / self.robots.len() as f32
        } else {
            0.0
        }
    }
}
