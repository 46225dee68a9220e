//! The topics of `metrics.mcap` a training step writes besides its stats,
//! and their typed messages. The same types are the coordinator protocol's
//! (`MetricsMessage`'s payloads, by `extern_path`): a worker's message
//! reaches the file as it was made, with one JSON encoding at the end.

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::EpisodeRecord;

/// The merged statistics of each update ([`crate::TrainStats`]).
pub const TRAIN_STATS: &str = "/train/stats";
/// Every training episode a rollout finished (`navthinker_env::TrainEpisode`).
pub const TRAIN_EPISODES: &str = "/train/episodes";
/// The world model's held-out metrics ([`WorldModelEval`]).
pub const WORLD_MODEL_EVAL: &str = "/worldmodel/eval";
/// What the world model's warm-up stages reached ([`WarmupMetrics`]).
pub const WORLD_MODEL_WARMUP: &str = "/worldmodel/warmup";
/// The held-out evaluation of the policy ([`crate::EvalMessage`]).
pub const EVAL_VAL: &str = "/eval/val";
/// The cluster's generations (the coordinator's) and state syncs ([`GenerationSync`]).
pub const CLUSTER_GENERATIONS: &str = "/cluster/generations";
/// A held-out depth frame ([`DepthImage`]).
pub const IMAGES_DEPTH: &str = "/images/depth";
/// The world model's prediction of that frame ([`DepthImage`]).
pub const IMAGES_PREDICTED_DEPTH: &str = "/images/predicted_depth";
/// The imagination panel ([`DepthImage`]). Top row: current depth, true next
/// depth after STOP, FORWARD, LEFT, RIGHT; bottom row: depth decoded from the
/// current features, then from each action's imagination.
pub const WORLD_MODEL_IMAGINED: &str = "/worldmodel/imagined";

/// One message of `metrics.mcap` that a training step makes and a worker
/// sends to the coordinator (the coordinator writes `/train/stats` and
/// `/eval/val` itself, from what it merged). The protocol's
/// `MetricsMessage.payload`: its variant is its topic.
#[derive(Clone, PartialEq, prost::Oneof)]
pub enum Metric {
    #[prost(message, tag = "3")]
    Episode(TrainEpisode),
    #[prost(message, tag = "4")]
    WorldModel(WorldModelEval),
    #[prost(message, tag = "5")]
    Warmup(WarmupMetrics),
    #[prost(message, tag = "6")]
    Synced(GenerationSync),
    #[prost(message, tag = "7")]
    Depth(DepthImage),
    #[prost(message, tag = "8")]
    PredictedDepth(DepthImage),
    #[prost(message, tag = "9")]
    Imagined(DepthImage),
}

impl Metric {
    /// The channel of `metrics.mcap` the message goes on.
    pub fn topic(&self) -> &'static str {
        match self {
            Metric::Episode(_) => TRAIN_EPISODES,
            Metric::WorldModel(_) => WORLD_MODEL_EVAL,
            Metric::Warmup(_) => WORLD_MODEL_WARMUP,
            Metric::Synced(_) => CLUSTER_GENERATIONS,
            Metric::Depth(_) => IMAGES_DEPTH,
            Metric::PredictedDepth(_) => IMAGES_PREDICTED_DEPTH,
            Metric::Imagined(_) => WORLD_MODEL_IMAGINED,
        }
    }

    /// The message as `metrics.mcap` stores it (JSON).
    pub fn to_json(&self) -> Value {
        let v = match self {
            Metric::Episode(m) => serde_json::to_value(m),
            Metric::WorldModel(m) => serde_json::to_value(m),
            Metric::Warmup(m) => serde_json::to_value(m),
            Metric::Synced(m) => serde_json::to_value(m),
            Metric::Depth(m) | Metric::PredictedDepth(m) | Metric::Imagined(m) => {
                serde_json::to_value(m)
            }
        };
        // Plain data with string keys: serde_json cannot fail on it.
        v.unwrap_or(Value::Null)
    }
}

/// The protocol's `MetricsMessage`: one [`Metric`].
#[derive(Clone, PartialEq, prost::Message)]
pub struct MetricsMessage {
    #[prost(oneof = "Metric", tags = "3, 4, 5, 6, 7, 8, 9")]
    pub payload: Option<Metric>,
}

impl From<Metric> for MetricsMessage {
    fn from(m: Metric) -> MetricsMessage {
        MetricsMessage { payload: Some(m) }
    }
}

/// `/train/episodes`: a finished training episode, tagged with the update it fed.
#[derive(Clone, PartialEq, prost::Message, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainEpisode {
    #[prost(uint64, tag = "1")]
    pub update: u64,
    #[prost(uint64, tag = "2")]
    pub env_step: u64,
    #[serde(flatten)]
    #[prost(message, optional, tag = "3")]
    pub record: Option<EpisodeRecord>,
}

/// Held-out metrics of the world model, each beside the copy-last-frame
/// guess `ẑ_{t+1} = z_t` that a model has to beat.
#[derive(Clone, Copy, PartialEq, prost::Message, Serialize, Deserialize)]
#[serde(default)]
pub struct WorldEval {
    #[prost(uint64, tag = "1")]
    pub windows: u64,
    /// Cosine similarity of `ẑ_{t+1}` to `z_{t+1}` over patches.
    #[prost(float, tag = "2")]
    pub cos_sim: f32,
    /// The same for the copy-last-frame guess.
    #[prost(float, tag = "3")]
    pub cos_sim_copy: f32,
    /// Cosine of the predicted change `ẑ_{t+1} − z_t` to the true change
    /// `z_{t+1} − z_t` (0 for the copy guess, 1 for a perfect model; not
    /// saturated the way `cos_sim` is when consecutive frames are alike).
    #[prost(float, tag = "4")]
    pub cos_sim_delta: f32,
    /// Latent MSE `‖ẑ_{t+1} − z_{t+1}‖²` per patch.
    #[prost(float, tag = "5")]
    pub latent: f32,
    #[prost(float, tag = "6")]
    pub latent_copy: f32,
    /// Depth decoded from `ẑ_{t+1}` against the true depth at `t+1` (normalized depth).
    #[prost(float, tag = "7")]
    pub depth_rmse: f32,
    /// The true depth at `t` as the guess for `t+1`.
    #[prost(float, tag = "8")]
    pub depth_rmse_copy: f32,
    /// Depth decoded from the true `z_{t+1}`: the decoder's own floor.
    #[prost(float, tag = "9")]
    pub depth_rmse_autoencode: f32,
    /// Trajectories decoded from `ẑ_{t+1}` (metres).
    #[prost(float, tag = "10")]
    pub ade: f32,
    #[prost(float, tag = "11")]
    pub fde: f32,
}

/// `/worldmodel/eval`: [`WorldEval`] after an update.
#[derive(Clone, PartialEq, prost::Message, Serialize, Deserialize)]
#[serde(default)]
pub struct WorldModelEval {
    #[prost(uint64, tag = "1")]
    pub update: u64,
    #[prost(uint64, tag = "2")]
    pub env_step: u64,
    /// Whether the windows are held out (a replay too small to hold any out
    /// is evaluated on training windows, and says so).
    #[prost(bool, tag = "3")]
    pub held_out: bool,
    #[serde(flatten)]
    #[prost(message, optional, tag = "4")]
    pub eval: Option<WorldEval>,
}

/// `/worldmodel/warmup`: where one warm-up stage of the world model ended
/// (before update 1). Fields are present for the stage that has them.
#[derive(Clone, PartialEq, prost::Message, Serialize, Deserialize)]
#[serde(default)]
pub struct WarmupMetrics {
    /// `encoder_pretrain` or `warmup_train`.
    #[prost(string, tag = "1")]
    pub stage: String,
    /// The encoder's pre-training: the depth L1 of its last step, over how many frames.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[prost(double, optional, tag = "2")]
    pub depth_l1: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[prost(uint64, optional, tag = "3")]
    pub frames: Option<u64>,
    /// The world model's warm-up: its last losses.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[prost(double, optional, tag = "4")]
    pub latent: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[prost(double, optional, tag = "5")]
    pub depth: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[prost(double, optional, tag = "6")]
    pub trajectory: Option<f64>,
}

/// `/cluster/generations`, a worker's part: rank 0 after the state sync of
/// a generation, where the members now are.
#[derive(Clone, PartialEq, prost::Message, Serialize, Deserialize)]
#[serde(default)]
pub struct GenerationSync {
    #[prost(uint64, tag = "1")]
    pub generation: u64,
    #[prost(uint32, tag = "2")]
    pub world: u32,
    /// The update the members hold after the sync.
    #[prost(uint64, tag = "3")]
    pub synced_update: u64,
    #[prost(uint64, tag = "4")]
    pub env_steps: u64,
    /// Where the state came from: `rank0` (sent down the ring), a checkpoint's path, or `fresh`.
    #[prost(string, tag = "5")]
    pub source: String,
    /// FNV-1a of the parameters after the sync, 16 hex digits.
    #[prost(string, tag = "6")]
    pub param_hash: String,
}

/// A time as Foxglove has it.
#[derive(Clone, Copy, PartialEq, Eq, prost::Message, Serialize, Deserialize)]
pub struct Timestamp {
    #[prost(uint64, tag = "1")]
    pub sec: u64,
    #[prost(uint32, tag = "2")]
    pub nsec: u32,
}

impl Timestamp {
    pub fn now() -> Timestamp {
        Timestamp::of_ns(crate::now_ns())
    }

    /// Nanoseconds since the Unix epoch.
    pub fn of_ns(t: u64) -> Timestamp {
        Timestamp { sec: t / 1_000_000_000, nsec: (t % 1_000_000_000) as u32 }
    }
}

/// A depth frame in [0, 1] as Foxglove's `RawImage` (`32FC1`, row 0 = top;
/// the bytes base64 in JSON, as Foxglove's JSON encoding has them), tagged
/// with the update it was taken after.
#[derive(Clone, PartialEq, prost::Message, Serialize, Deserialize)]
pub struct DepthImage {
    #[prost(message, optional, tag = "1")]
    pub timestamp: Option<Timestamp>,
    #[prost(string, tag = "2")]
    pub frame_id: String,
    #[prost(uint32, tag = "3")]
    pub width: u32,
    #[prost(uint32, tag = "4")]
    pub height: u32,
    #[prost(string, tag = "5")]
    pub encoding: String,
    /// Bytes per row.
    #[prost(uint32, tag = "6")]
    pub step: u32,
    #[serde(with = "base64_bytes")]
    #[prost(bytes = "vec", tag = "7")]
    pub data: Vec<u8>,
    #[prost(uint64, tag = "8")]
    pub update: u64,
    #[prost(uint64, tag = "9")]
    pub env_step: u64,
}

impl DepthImage {
    /// A `width × height` frame (row-major) taken now.
    pub fn new(frame_id: &str, width: usize, height: usize, depth: &[f32]) -> DepthImage {
        DepthImage {
            timestamp: Some(Timestamp::now()),
            frame_id: frame_id.to_string(),
            width: width as u32,
            height: height as u32,
            encoding: "32FC1".into(),
            step: (width * 4) as u32,
            data: depth.iter().flat_map(|x| x.to_le_bytes()).collect(),
            update: 0,
            env_step: 0,
        }
    }

    /// A square `side × side` frame.
    pub fn square(frame_id: &str, side: usize, depth: &[f32]) -> DepthImage {
        DepthImage::new(frame_id, side, side, depth)
    }

    /// The frame tagged with the update (and robot-steps) it was taken after.
    pub fn at(mut self, update: u64, env_step: u64) -> DepthImage {
        (self.update, self.env_step) = (update, env_step);
        self
    }
}

/// Bytes as standard base64 text in JSON.
mod base64_bytes {
    use base64::Engine;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(b: &[u8], s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&base64::engine::general_purpose::STANDARD.encode(b))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<u8>, D::Error> {
        let text = String::deserialize(d)?;
        base64::engine::general_purpose::STANDARD.decode(text).map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_depth_image_is_foxglove_json_with_base64_bytes() {
        // 1.0f32 = 00 00 80 3f.
        let m =
            serde_json::to_value(DepthImage::square("robot", 1, &[1.0]).at(3, 30)).expect("json");
        assert_eq!(m["data"], "AACAPw==");
        assert_eq!(
            (m["width"].as_u64(), m["step"].as_u64(), m["update"].as_u64(), m["encoding"].as_str()),
            (Some(1), Some(4), Some(3), Some("32FC1"))
        );
        assert!(m["timestamp"]["sec"].as_u64().is_some_and(|s| s > 0));
        let back: DepthImage = serde_json::from_value(m).expect("read back");
        assert_eq!(back.data, 1.0f32.to_le_bytes());
    }

    #[test]
    fn the_world_models_metrics_are_flat_in_json() {
        let m = WorldModelEval {
            update: 4,
            env_step: 40,
            held_out: true,
            eval: Some(WorldEval { windows: 8, depth_rmse: 0.5, ..Default::default() }),
        };
        let v = serde_json::to_value(&m).expect("json");
        assert_eq!((v["update"].as_u64(), v["windows"].as_u64()), (Some(4), Some(8)));
        assert_eq!((v["depth_rmse"].as_f64(), v["held_out"].as_bool()), (Some(0.5), Some(true)));
        assert!(v.get("eval").is_none());
        let w = WarmupMetrics {
            stage: "encoder_pretrain".into(),
            depth_l1: Some(0.1),
            ..Default::default()
        };
        let v = serde_json::to_value(&w).expect("json");
        assert!(v.get("latent").is_none() && v["depth_l1"] == 0.1);
    }
}
