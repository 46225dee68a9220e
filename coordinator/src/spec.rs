//! What a job is before it starts: its spec, built from the values a caller
//! resolved from its configuration, and where a run starts (a new run, or
//! the newest checkpoint of a stopped one).

use std::path::{Path, PathBuf};
use std::time::Duration;

use navthinker_proto::pb;
use navthinker_runfiles::{ResumeRecord, list_checkpoints, newest_checkpoint};

use crate::{CoordinatorError, Job};

/// Everything a coordinator needs.
#[derive(Debug, Clone)]
pub struct CoordinatorSpec {
    pub config_toml: String,
    pub run_dir: PathBuf,
    pub job: Job,
    /// The first generation starts when this many workers are connected.
    pub expected_workers: usize,
    pub heartbeat_timeout: Duration,
    pub heartbeat_interval: Duration,
    /// Training scenes and their episode counts (dealt into shards).
    pub scenes: Vec<(String, usize)>,
    /// Required on every call when set.
    pub token: Option<String>,
    /// Serve over TLS with this identity.
    pub tls: Option<navthinker_proto::ServerTls>,
    /// A resumed job: the checkpoint every worker loads first, and its update.
    pub resume: Option<(PathBuf, u64)>,
    /// Give up when no worker is connected for this long after the first generation.
    pub idle_timeout: Duration,
}

/// A job's heartbeat and reconnect times (`train.cluster`).
#[derive(Debug, Clone, Copy)]
pub struct Timing {
    pub heartbeat_timeout: Duration,
    pub heartbeat_interval: Duration,
    /// Give up when no worker is connected for this long after the first generation.
    pub idle_timeout: Duration,
}

impl CoordinatorSpec {
    /// `job` in `run_dir` (made absolute) once `workers` are connected: a new
    /// job without scenes, checkpoint, token or TLS (set them on the result).
    pub fn new(
        config_toml: String,
        run_dir: PathBuf,
        job: Job,
        workers: usize,
        t: Timing,
    ) -> CoordinatorSpec {
        CoordinatorSpec {
            config_toml,
            run_dir: std::path::absolute(&run_dir).unwrap_or(run_dir),
            job,
            expected_workers: workers,
            heartbeat_timeout: t.heartbeat_timeout,
            heartbeat_interval: t.heartbeat_interval,
            scenes: Vec::new(),
            token: None,
            tls: None,
            resume: None,
            idle_timeout: t.idle_timeout,
        }
    }
}

/// An evaluation job: every episode of the file `episodes` (`count` of them)
/// run once by `checkpoint`'s networks, `batch` environments per worker.
#[derive(Debug, Clone, Copy)]
pub struct EvalRequest<'a> {
    pub checkpoint: &'a Path,
    pub episodes: &'a Path,
    pub count: usize,
    /// The most likely action instead of a sampled one.
    pub greedy: bool,
    pub seed: u64,
    pub batch: usize,
}

impl Job {
    /// The evaluation job `r` asks for, with absolute paths (the workers may run elsewhere).
    pub fn eval(r: EvalRequest) -> Job {
        let absolute =
            |p: &Path| std::path::absolute(p).unwrap_or(p.to_path_buf()).display().to_string();
        let task = pb::EvalTask {
            checkpoint: absolute(r.checkpoint),
            episodes: absolute(r.episodes),
            indices: Vec::new(),
            greedy: r.greedy,
            seed: r.seed,
            batch: r.batch as u32,
            count: 0,
        };
        Job::Eval { task, episodes: r.count }
    }
}

/// Where a training job in `run_dir` starts: a resumed run from its newest
/// readable checkpoint (and its update), a new one from nothing, in a
/// directory without checkpoints (a new run never writes over a stopped one).
pub fn start_point(
    run_dir: &Path,
    resume: bool,
) -> Result<Option<(PathBuf, u64)>, CoordinatorError> {
    if resume {
        return match resume_point(run_dir)? {
            Some(p) => Ok(Some(p)),
            None => Err(CoordinatorError::NothingToResume(run_dir.join("checkpoints"))),
        };
    }
    if !list_checkpoints(&run_dir.join("checkpoints"))?.is_empty() {
        return Err(CoordinatorError::HasCheckpoints(run_dir.to_path_buf()));
    }
    Ok(None)
}

/// The newest checkpoint of a run directory, as the coordinator resumes it.
pub fn resume_point(run_dir: &Path) -> Result<Option<(PathBuf, u64)>, CoordinatorError> {
    match newest_checkpoint(&run_dir.join("checkpoints"))? {
        Some((p, ck, _)) => {
            let u = ResumeRecord::of(&ck, &p)?.update;
            Ok(Some((p, u)))
        }
        None => Ok(None),
    }
}
