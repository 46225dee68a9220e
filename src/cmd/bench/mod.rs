//! `navthinker bench`: throughput of the simulator, the networks, the ring.

mod allreduce;
mod serve;

use allreduce::{bench_allreduce, bench_allreduce_peer};

use std::path::PathBuf;

use anyhow::{Result, anyhow, bail};
use clap::Subcommand;
use navthinker_env::orca;
use navthinker_train::AppConfig;
use serde_json::json;

#[derive(Debug, Subcommand)]
pub enum BenchCmd {
    /// Acts/s and client-measured latency of the policy server (in this process, on loopback)
    /// with 1, 8, 32 concurrent sessions, each acting as soon as its last reply arrives
    /// (or, with --rate, at its robot's control rate).
    Serve {
        #[arg(long)]
        checkpoint: PathBuf,
        /// Concurrent sessions per measurement, comma separated.
        #[arg(long, default_value = "1,8,32", value_delimiter = ',')]
        sessions: Vec<usize>,
        /// Seconds per measurement (after a one-second warm-up).
        #[arg(long, default_value_t = 5.0)]
        seconds: f32,
        /// Use the bidirectional stream instead of unary calls.
        #[arg(long)]
        stream: bool,
        /// The server's batching window, milliseconds.
        #[arg(long, default_value_t = 2.0)]
        batch_window_ms: f32,
        /// Sessions ask for the per-action lookahead summary.
        #[arg(long)]
        lookahead_summary: bool,
        /// Each session acts at this many Hz, as a robot's control loop does (a
        /// random phase per session; an act whose reply comes after the next
        /// tick makes the next act go at once, and counts as late), instead of
        /// closed loop as fast as replies come. 0: closed loop.
        #[arg(long, default_value_t = 0.0)]
        rate: f32,
        #[arg(long)]
        json: bool,
    },
    /// Robot-steps/s of the vectorized environment (depth, humans, resets).
    Env {
        #[arg(long, default_value_t = 1)]
        threads: usize,
        #[arg(long, default_value_t = 6)]
        humans: usize,
        /// Environments in the VecEnv (default: 4 per thread).
        #[arg(long)]
        envs: Option<usize>,
        #[arg(long, default_value_t = 2000)]
        steps: usize,
        #[arg(long, default_value_t = 5)]
        repeats: usize,
        #[arg(long)]
        json: bool,
    },
    /// Policy, encoder and world-model timings, and the PyTorch-comparable reference net.
    Model {
        /// Backend: flex (default), tch, tch-cuda[:N], cuda[:N] (the last three need their cargo feature).
        #[arg(long, default_value = "flex")]
        backend: String,
        /// Timed repetitions per figure (medians are reported).
        #[arg(long, default_value_t = 10)]
        iters: usize,
        #[arg(long, default_value_t = 2)]
        warmup: usize,
        /// Time the networks of the configuration's `[train.model]` at its
        /// `env.depth.resolution` (e.g. `--config configs/paper.toml`)
        /// instead of the fixed 64×64 CPU networks.
        #[arg(long)]
        train_model: bool,
        /// Environments in the timed PPO step (32 steps each).
        #[arg(long, default_value_t = 8)]
        train_envs: usize,
        /// Windows per timed world-model step.
        #[arg(long, default_value_t = 32)]
        wm_batch: usize,
        /// Time only Depth-Anything-V2's ViT-S/14 encoder (`train.encoder.kind = "dav2-vits"`)
        /// on `env.depth.resolution` depth resized to this side (518: the paper's), batches 1 and 8.
        #[arg(long)]
        dav2: Option<usize>,
        #[arg(long)]
        json: bool,
    },
    /// The training step of one rank in this process: robot-steps/s after the
    /// warm-up and where each update's time goes (medians).
    Train {
        /// The method to time (default: train.method of the configuration).
        #[arg(long)]
        method: Option<String>,
        /// Timed updates after the warm-up.
        #[arg(long, default_value_t = 5)]
        updates: u64,
        /// Compute backend (default: train.backend of the configuration).
        #[arg(long)]
        backend: Option<String>,
        /// Leave the scene caches empty: the timed updates then include first
        /// visits to episodes (goal fields, human route legs) as a run's first updates do.
        #[arg(long)]
        cold_caches: bool,
        #[arg(long)]
        json: bool,
    },
    /// Ring all-reduce throughput between real processes on loopback.
    Allreduce {
        #[arg(long, default_value_t = 2)]
        workers: usize,
        #[arg(long, default_value_t = 16_000_000)]
        floats: usize,
        /// Timed all-reduces (the median is reported).
        #[arg(long, default_value_t = 20)]
        iters: usize,
        /// Frames with their MAC (`train.cluster.ring_macs`), to measure what it costs.
        #[arg(long)]
        macs: bool,
        #[arg(long)]
        json: bool,
    },
    /// One peer of `bench allreduce` (started by it).
    #[command(hide = true)]
    AllreducePeer {
        #[arg(long)]
        rank: usize,
        #[arg(long)]
        world: usize,
        #[arg(long)]
        floats: usize,
        #[arg(long)]
        iters: usize,
        #[arg(long)]
        macs: bool,
    },
    /// Frames/s of the mesh ray caster on one thread, for a mesh file (glTF/GLB, PLY, OBJ).
    Render {
        /// The mesh.
        #[arg(long)]
        scene: std::path::PathBuf,
        /// The file's up axis, y or z (default: detected).
        #[arg(long)]
        up: Option<String>,
        /// The file's unit, m, cm or mm (default: detected).
        #[arg(long)]
        unit: Option<String>,
        /// Square resolutions to time.
        #[arg(long, value_delimiter = ',', default_value = "128,256")]
        resolutions: Vec<usize>,
        /// Camera poses per pass.
        #[arg(long, default_value_t = 200)]
        poses: usize,
        #[arg(long, default_value_t = 5)]
        repeats: usize,
        #[arg(long)]
        json: bool,
    },
    /// RVO2's Circle example through our ORCA.
    OrcaCircle {
        #[arg(long, default_value_t = 250)]
        agents: usize,
        #[arg(long, default_value_t = 20000)]
        max_steps: usize,
        #[arg(long)]
        json: bool,
    },
}

pub fn bench(cfg: &AppConfig, c: BenchCmd) -> Result<()> {
    match c {
        BenchCmd::Serve {
            checkpoint,
            sessions,
            seconds,
            stream,
            batch_window_ms,
            lookahead_summary,
            rate,
            json,
        } => serve::bench_serve(
            &checkpoint,
            &sessions,
            seconds,
            stream,
            batch_window_ms,
            lookahead_summary,
            rate,
            json,
        ),
        BenchCmd::Train { method, updates, backend, cold_caches, json } => {
            bench_train(cfg, method, updates, backend, cold_caches, json)
        }
        BenchCmd::Allreduce { workers, floats, iters, macs, json } => {
            bench_allreduce(workers, floats, iters, macs, json)
        }
        BenchCmd::AllreducePeer { rank, world, floats, iters, macs } => {
            bench_allreduce_peer(rank, world, floats, iters, macs)
        }
        BenchCmd::Env { threads, humans, envs, steps, repeats, json } => {
            bench_env(cfg, threads, humans, envs, steps, repeats, json)
        }
        BenchCmd::Render { scene, up, unit, resolutions, poses, repeats, json } => {
            let opts = navthinker_env::mesh::MeshOptions {
                up: up.map(|s| s.parse()).transpose()?,
                unit: unit.map(|s| s.parse()).transpose()?,
            };
            bench_render(cfg, &scene, &opts, &resolutions, poses, repeats, json)
        }
        BenchCmd::Model {
            backend,
            iters,
            warmup,
            train_model,
            train_envs,
            wm_batch,
            dav2,
            json,
        } => {
            if iters == 0 || train_envs == 0 || wm_batch == 0 {
                bail!("--iters, --train-envs and --wm-batch must be >= 1");
            }
            let backend: navthinker_model::Backend = backend.parse()?;
            match dav2 {
                Some(size) => bench_dav2(cfg, backend, warmup, iters, size, json),
                None => {
                    let sizes = (train_model, train_envs, wm_batch);
                    bench_networks(cfg, backend, iters, warmup, sizes, json)
                }
            }
        }
        BenchCmd::OrcaCircle { agents, max_steps, json } => bench_orca(agents, max_steps, json),
    }
}

/// `bench train`: the training step of `cfg` (or another method and backend), timed.
fn bench_train(
    cfg: &AppConfig,
    method: Option<String>,
    updates: u64,
    backend: Option<String>,
    cold_caches: bool,
    json: bool,
) -> Result<()> {
    let mut cfg = cfg.clone();
    if let Some(m) = method {
        cfg.train.method = m.parse().map_err(|e| anyhow!("--method: {e}"))?;
    }
    if let Some(b) = backend {
        cfg.train.backend = b;
    }
    let r = navthinker_train::bench_train(&cfg, updates, !cold_caches)?;
    if json {
        println!("{}", serde_json::to_string(&r)?);
    } else {
        println!(
            "{} on {}: {:.0} robot-steps/s, bound {:.0} ({:.0} %) ({} updates after a {:.1} s warm-up, {:.0} robot-steps each, {} threads, caches {}); medians per update:",
            r.method,
            r.backend,
            r.sps,
            r.bound_sps,
            100.0 * r.sps / r.bound_sps.max(1e-9),
            r.updates,
            r.warmup_s,
            r.robot_steps_per_update,
            r.threads,
            if r.warm_caches { "warm" } else { "cold" }
        );
        for (k, v) in &r.breakdown {
            println!("  {k:<20} {v:>8.3} s");
        }
        println!("each piece alone (the bound):");
        for (k, v) in &r.bound {
            println!("  {k:<20} {v:>8.3} s");
        }
        println!("parameter hash {}", r.param_hash);
    }
    Ok(())
}

/// `bench env`: the simulator's robot-steps per second.
fn bench_env(
    cfg: &AppConfig,
    threads: usize,
    humans: usize,
    envs: Option<usize>,
    steps: usize,
    repeats: usize,
    json: bool,
) -> Result<()> {
    if threads == 0 || steps == 0 || repeats == 0 {
        bail!("--threads, --steps and --repeats must be >= 1");
    }
    let envs = envs.unwrap_or(4 * threads);
    let r = navthinker_env::bench::bench_env(&cfg.env, threads, envs, humans, steps, repeats)?;
    if json {
        println!(
            "{}",
            json!({"robot_steps_per_s": r.robot_steps_per_s, "threads": r.threads, "humans": r.humans, "resolution": r.resolution, "envs": r.envs, "cold_reset_ms": r.cold_reset_ms})
        );
    } else {
        println!(
            "{:.0} robot-steps/s ({} thread(s), {} envs, {} humans, {}² depth; median of {}); a reset into a new episode costs {:.1} ms",
            r.robot_steps_per_s,
            r.threads,
            r.envs,
            r.humans,
            r.resolution,
            r.repeats,
            r.cold_reset_ms
        );
    }
    Ok(())
}

/// `bench render`: depth frames per second on a mesh.
fn bench_render(
    cfg: &AppConfig,
    scene: &std::path::Path,
    opts: &navthinker_env::mesh::MeshOptions,
    resolutions: &[usize],
    poses: usize,
    repeats: usize,
    json: bool,
) -> Result<()> {
    if resolutions.is_empty()
        || resolutions.iter().any(|&n| n == 0 || n > 4096)
        || poses == 0
        || repeats == 0
    {
        bail!("--resolutions must be in 1..=4096, --poses and --repeats >= 1");
    }
    let m = navthinker_env::mesh::load(scene, opts)?;
    let r = navthinker_env::bench::bench_render_mesh(
        &m.mesh,
        resolutions,
        poses,
        repeats,
        cfg.env.depth.height,
    )?;
    if json {
        println!("{}", serde_json::to_string(&r)?);
    } else {
        println!("{}", m.describe());
        println!(
            "BVH built in {:.0} ms; {} poses, {:.0} % of pixels hit within 10 m; one thread, medians of {}:",
            r.bvh_build_ms,
            r.poses,
            100.0 * r.hit_fraction,
            r.repeats
        );
        for row in &r.rows {
            println!(
                "  {:>4}²: {:>8.0} frames/s  {:>6.2} M rays/s",
                row.resolution,
                row.frames_per_s,
                row.rays_per_s / 1e6
            );
        }
    }
    Ok(())
}

/// `bench model --dav2 SIZE`: Depth-Anything-V2's encoder at input side `size`.
fn bench_dav2(
    cfg: &AppConfig,
    backend: navthinker_model::Backend,
    warmup: usize,
    iters: usize,
    size: usize,
    json: bool,
) -> Result<()> {
    if size == 0 || !size.is_multiple_of(14) || size > 1036 {
        bail!(
            "--dav2 {size}: give the input side, a multiple of 14 up to 1036 (518: the paper's, 224)"
        );
    }
    let side = cfg.env.depth.resolution;
    let rows =
        navthinker_model::bench::bench_dav2_encoder(backend, warmup, iters, side, size, &[1, 8])?;
    if json {
        let r: Vec<_> = rows
            .iter()
            .map(
                |&(b, ms)| serde_json::json!({"batch": b, "ms": ms, "ms_per_frame": ms / b as f64}),
            )
            .collect();
        println!(
            "{}",
            serde_json::json!({"backend": backend.to_string(), "encoder": "dav2-vits", "depth_side": side, "input_size": size, "tokens": (size / 14) * (size / 14), "iters": iters, "results": r})
        );
    } else {
        println!(
            "Depth-Anything-V2 ViT-S/14 encoder, {side}² depth resized to {size}² ({} tokens), backend {backend}, medians of {iters} (ms):",
            (size / 14) * (size / 14)
        );
        for (b, ms) in rows {
            println!("  batch {b:2}  {ms:9.1}  ({:.1} per frame)", ms / b as f64);
        }
    }
    Ok(())
}

/// `bench model`: the networks' steps; `(train_model, train_envs, wm_batch)`:
/// the configured networks instead of the bench's, the PPO batch's
/// environments, the world model's batch.
fn bench_networks(
    cfg: &AppConfig,
    backend: navthinker_model::Backend,
    iters: usize,
    warmup: usize,
    (train_model, train_envs, wm_batch): (bool, usize, usize),
    json: bool,
) -> Result<()> {
    let networks = if train_model {
        let h = &cfg.env.humans;
        Some(cfg.train.learner().networks(navthinker_learner::ObsShape {
            side: cfg.env.depth.resolution,
            humans: h.max_count,
            horizon: h.future_steps,
        })?)
    } else {
        None
    };
    let opts = navthinker_model::bench::BenchOptions {
        backend,
        iters,
        warmup,
        networks,
        train_envs,
        wm_batch,
    };
    let r = navthinker_model::bench::bench_model(&opts)?;
    if json {
        println!("{}", serde_json::to_string(&r)?);
    } else {
        println!(
            "backend {} ({} threads), {}² depth, medians of {} (ms):",
            r.backend, r.threads, r.resolution, r.iters
        );
        for (name, v) in [
            ("policy inference, batch 8", r.policy_infer_ms_b8),
            ("policy inference, batch 32", r.policy_infer_ms_b32),
            (&format!("policy PPO step, batch {}", r.policy_train_batch), r.policy_train_ms),
            ("imagine 4 actions, batch 8", r.wm_imagine_ms_b8),
            ("world-model step", r.wm_train_ms),
            ("patch encoder, batch 8", r.encoder_ms_b8),
            ("reference PPO step, batch 256", r.ref_train_ms_b256),
            ("reference inference, batch 256", r.ref_infer_ms_b256),
        ] {
            println!("  {name:32} {v:9.2}");
        }
    }
    Ok(())
}

/// `bench orca-circle`: ORCA agents crossing a circle.
fn bench_orca(agents: usize, max_steps: usize, json: bool) -> Result<()> {
    if agents == 0 {
        bail!("--agents must be >= 1");
    }
    let r = orca::circle_benchmark(agents, max_steps);
    if json {
        println!(
            "{}",
            json!({"agents": r.agents, "steps_to_finish": r.steps_to_finish, "agent_steps_per_s": r.agent_steps_per_s, "min_center_distance": r.min_center_distance})
        );
    } else {
        let steps =
            r.steps_to_finish.map_or("did not finish".to_string(), |s| format!("{s} steps"));
        println!(
            "circle of {} agents: {steps}, {:.0} agent-steps/s, min centre distance {:.3}",
            r.agents, r.agent_steps_per_s, r.min_center_distance
        );
    }
    Ok(())
}
