//! A NavThinker run directory and the files in it, with no ML dependency
//! (the coordinator writes them without compiling burn):
//!
//! * `metrics.mcap`: JSON messages with JSON schemas on fixed channels, plus
//!   `foxglove.RawImage` frames in Foxglove's JSON encoding ([`MetricsWriter`]);
//!   the typed messages of its channels ([`TrainStats`], [`EvalMessage`],
//!   [`Metric`] and its kinds, the episode records [`EpisodeRecord`]);
//! * `checkpoints/ckpt-<update>.mcap`: named records as attachments and a
//!   `resume` metadata record ([`Checkpoint`], [`ResumeRecord`]), which
//!   names the builds that trained the run ([`BuildInfo`]);
//! * one atomic write (temp file, fsync, rename, directory fsync) for every
//!   file of a run ([`write_atomic`]).
//!
//! Attachments carry CRCs, which reading checks, so a damaged checkpoint is
//! skipped, never loaded.

mod atomic;
mod build;
mod checkpoint;
mod error;
mod hash;
mod metrics;
mod records;
mod stats;
pub mod topics;

pub use atomic::{write_atomic, write_atomic_with};
pub use build::{BuildInfo, extend_builds};
pub use checkpoint::{
    Checkpoint, ResumeRecord, checkpoint_bytes, checkpoint_path, checkpoint_update,
    list_checkpoints, newest_checkpoint, parse_checkpoint, read_checkpoint, write_checkpoint,
};
pub use error::RunsError;
pub use hash::{config_hash, fnv1a};
pub use metrics::{BufferedSink, CHANNELS, MetricsSink, MetricsWriter, RAW_IMAGE_SCHEMA, now_ns};
pub use records::{EpisodeRecord, RobotRecord};
pub use stats::{EvalMessage, Merge, TrainStats};
pub use topics::{
    DepthImage, GenerationSync, Metric, MetricsMessage, Timestamp, TrainEpisode, WarmupMetrics,
    WorldEval, WorldModelEval,
};
