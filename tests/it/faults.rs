//! The fault matrix: one scripted schedule per failure the cluster must
//! survive (or end cleanly from, naming its last checkpoint), with real
//! processes on loopback and `configs/smoke.toml`. Each asserts the run's
//! invariants: every update logged once, all ranks' parameters identical
//! (and finite where a checkpoint is read back). The kills mid-rollout and
//! mid-all-reduce, the restarted and the paused coordinator and the
//! rollback are in `tests/cluster.rs`; the raw-client membership checks in
//! the coordinator's unit tests.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the test failing

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

use crate::common::{Coordinator, metrics, reap, scratch, signal, worker};
use nix::sys::signal::Signal;
use serde_json::Value;

fn dir(name: &str) -> crate::common::Scratch {
    scratch("faults", name)
}

fn start(run: &Path, updates: u64, workers: usize, envs: &[(&str, &str)]) -> Coordinator {
    let (u, w) = (updates.to_string(), workers.to_string());
    Coordinator::start(
        &[
            "--config",
            "configs/smoke.toml",
            "coordinator",
            "--listen",
            "127.0.0.1:0",
            "--run-dir",
            run.to_str().unwrap(),
            "--updates",
            &u,
            "--workers",
            &w,
            "--json",
        ],
        envs,
    )
}

/// Each of `updates` once and in order, with identical parameters on every rank.
fn updates_once_and_identical(m: &BTreeMap<String, Vec<Value>>) -> Vec<u64> {
    let stats = &m["/train/stats"];
    let ups: Vec<u64> = stats.iter().map(|s| s["update"].as_u64().unwrap()).collect();
    assert!(ups.windows(2).all(|w| w[0] < w[1]), "each update once, in order: {ups:?}");
    for s in stats {
        let h = s["cluster/param_hashes"].as_array().unwrap();
        assert!(h.iter().all(|x| x == &h[0]), "parameters differ across ranks: {s}");
    }
    ups
}

fn hash_at(m: &BTreeMap<String, Vec<Value>>, update: u64) -> String {
    m["/train/stats"].iter().find(|s| s["update"] == update).unwrap()["cluster/param_hashes"][0]
        .as_str()
        .unwrap()
        .to_string()
}

/// One rank's gradients turn NaN from update 3 on. Before, the all-reduce
/// spread them to every rank's weights (identical NaN hashes, no alarm).
/// Now every rank skips those steps (the weights stay those of update 2),
/// the stats count them, and after `train.max_nonfinite_updates` (2) such
/// updates in a row the job stops as failed, naming its last checkpoint.
#[test]
fn a_nan_gradient_on_one_rank_is_skipped_everywhere_then_the_run_stops() {
    let d = dir("nan");
    let rd = d.join("run");
    let envs = [
        ("NAVTHINKER__TRAIN__MAX_NONFINITE_UPDATES", "2"),
        ("NAVTHINKER__TRAIN__EVAL__EVERY", "0"),
        ("NAVTHINKER__TRAIN__CLUSTER__SYNC_FRAC", "1.0"),
    ];
    let c = start(&rd, 8, 2, &envs);
    let ws = vec![
        worker(&c.addr, &["--name", "w0"]),
        worker(&c.addr, &["--name", "w1", "--nan-from", "3"]),
    ];
    let (status, _, log) = c.exit(300);
    reap(ws);
    let log = log.join("\n");
    assert!(!status.success(), "a diverged run is a failed job");
    assert!(log.contains("2 updates in a row had a non-finite gradient"), "{log}");
    assert!(log.contains("its last checkpoint is"), "the last checkpoint named: {log}");
    let m = metrics(&rd.join("metrics.mcap"));
    assert_eq!(updates_once_and_identical(&m), vec![1, 2, 3, 4]);
    for s in &m["/train/stats"] {
        let skipped = s.get("losses/nonfinite_steps").and_then(Value::as_f64).unwrap_or(0.0);
        if s["update"].as_u64().unwrap() >= 3 {
            assert!(skipped > 0.0, "the skipped steps are counted: {s}");
        } else {
            assert_eq!(skipped, 0.0, "{s}");
        }
    }
    // Every step was skipped (both ranks train the world model every update): the weights did not move.
    assert_eq!(hash_at(&m, 4), hash_at(&m, 2), "updates 3 and 4 changed no weight");
    assert_ne!(hash_at(&m, 2), hash_at(&m, 1));
    // The checkpoint of update 4 holds those same, finite weights.
    assert!(log.contains("ckpt-4.mcap"), "{log}");
    let meta = crate::common::checkpoint_meta(&rd.join("checkpoints/ckpt-4.mcap"));
    assert_eq!(meta["param_hash"], hash_at(&m, 2));
}

/// Rank 0 cannot write the checkpoint of update 2 (the path of its
/// temporary file is taken by a directory: the write fails, as on a full
/// disk or a read-only directory). Before, rank 0 died, and the next rank 0 died in turn. Now the job goes on, says so, and writes the
/// checkpoint of update 4.
#[test]
fn a_checkpoint_that_cannot_be_written_does_not_end_the_job() {
    let d = dir("ckpt");
    let rd = d.join("run");
    std::fs::create_dir_all(rd.join("checkpoints/.ckpt-2.mcap.tmp/taken")).unwrap();
    // With MACs on every ring frame, too.
    let envs = [
        ("NAVTHINKER__TRAIN__EVAL__EVERY", "0"),
        ("NAVTHINKER__TRAIN__CLUSTER__RING_MACS", "true"),
    ];
    let c = start(&rd, 4, 2, &envs);
    let ws = vec![worker(&c.addr, &[]), worker(&c.addr, &[])];
    c.wait_for("could not write its checkpoint", 180);
    let out = c.finish(300);
    reap(ws);
    assert_eq!(out["updates"], 4, "{out}");
    assert_eq!(out["generations"], 1, "nobody died: {out}");
    assert!(out["checkpoint"].as_str().unwrap().ends_with("ckpt-4.mcap"), "{out}");
    assert_eq!(updates_once_and_identical(&metrics(&rd.join("metrics.mcap"))), vec![1, 2, 3, 4]);
}

/// In one process: a periodic checkpoint that fails is a warning, the run
/// goes on; a final checkpoint that fails ends the run with an error that
/// names the last checkpoint written. (A run directory with checkpoints is
/// only resumed, so here the temporary file's path is the one taken.)
#[test]
fn in_process_a_failed_checkpoint_is_a_warning_and_a_failed_final_one_an_error() {
    let d = dir("ckpt-in-process");
    let rd = d.join("run");
    std::fs::create_dir_all(rd.join("checkpoints/.ckpt-2.mcap.tmp/taken")).unwrap();
    let train = |updates: &str| {
        crate::common::bin()
            .args([
                "train",
                "--in-process",
                "--config",
                "configs/smoke.toml",
                "--run-dir",
                rd.to_str().unwrap(),
                "--updates",
                updates,
                "--json",
            ])
            .env("NAVTHINKER__TRAIN__EVAL__EVERY", "0")
            .output()
            .unwrap()
    };
    let o = train("4");
    let err = crate::common::stderr(&o);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("update 2: checkpoint not written"), "{err}");
    assert!(rd.join("checkpoints/ckpt-4.mcap").is_file());
    // Again from scratch, with the final checkpoint's path taken too.
    std::fs::remove_dir_all(&rd).unwrap();
    std::fs::create_dir_all(rd.join("checkpoints/.ckpt-2.mcap.tmp/taken")).unwrap();
    std::fs::create_dir_all(rd.join("checkpoints/.ckpt-6.mcap.tmp/taken")).unwrap();
    let o = train("6");
    let err = crate::common::stderr(&o);
    assert!(!o.status.success());
    assert!(
        err.contains("update 6: the final checkpoint could not be written")
            && err.contains("its last checkpoint is")
            && err.contains("ckpt-4.mcap"),
        "{err}"
    );
}

/// A worker paused past the heartbeat timeout is evicted; when it
/// continues, the coordinator no longer knows it, so it registers again and
/// joins a later generation. Before, it sat idle until the job ended.
#[test]
fn an_evicted_worker_registers_again_and_rejoins() {
    let d = dir("evicted");
    let rd = d.join("run");
    let envs = [
        ("NAVTHINKER__TRAIN__CLUSTER__HEARTBEAT_TIMEOUT_S", "3"),
        ("NAVTHINKER__TRAIN__EVAL__EVERY", "0"),
    ];
    let c = start(&rd, 10, 2, &envs);
    let ws = vec![worker(&c.addr, &["--name", "w0"]), worker(&c.addr, &["--name", "w1"])];
    c.wait_for("update 2/10", 180);
    signal(ws[1].id(), Signal::SIGSTOP);
    c.wait_for("left: no heartbeat within the timeout", 30);
    std::thread::sleep(Duration::from_secs(1));
    signal(ws[1].id(), Signal::SIGCONT);
    c.wait_for("(w1) registered", 60);
    let (status, out, _) = c.exit(300);
    reap(ws);
    assert!(status.success());
    let out: Value = serde_json::from_str(out.last().unwrap()).unwrap();
    assert_eq!(out["updates"], 10, "{out}");
    let m = metrics(&rd.join("metrics.mcap"));
    updates_once_and_identical(&m);
    assert_eq!(
        m["/train/stats"].last().unwrap()["cluster/world"],
        2,
        "w1 is back in the last generation"
    );
}

/// A member that heartbeats but never joins the ring (its training stuck)
/// used to stall the job forever: every new generation kept it. Now its
/// neighbours name it in their ring faults, it reported none itself, so it
/// is evicted; when it comes back it is evicted again, and then refused.
#[test]
fn a_member_that_never_joins_the_ring_is_evicted_and_the_job_goes_on() {
    let d = dir("no-ring");
    let rd = d.join("run");
    let envs = [
        ("NAVTHINKER__TRAIN__CLUSTER__CONNECT_TIMEOUT_S", "3"),
        ("NAVTHINKER__TRAIN__EVAL__EVERY", "0"),
    ];
    let c = start(&rd, 6, 3, &envs);
    let ws = vec![
        worker(&c.addr, &["--name", "w0"]),
        worker(&c.addr, &["--name", "w1"]),
        worker(&c.addr, &["--name", "stuck", "--no-ring"]),
    ];
    c.wait_for("(stuck) evicted", 120);
    let (status, out, log) = c.exit(300);
    reap(ws);
    assert!(status.success(), "{log:?}");
    let out: Value = serde_json::from_str(out.last().unwrap()).unwrap();
    assert_eq!(out["updates"], 6, "{out}");
    let m = metrics(&rd.join("metrics.mcap"));
    assert_eq!(updates_once_and_identical(&m), (1..=6).collect::<Vec<_>>());
    assert_eq!(m["/train/stats"].last().unwrap()["cluster/world"], 2);
    let evictions = log.iter().filter(|l| l.contains("(stuck) evicted")).count() + 1;
    assert!(evictions <= 2, "evicted at most twice: {log:?}");
}

/// Peak resident memory of process `pid` so far, in KiB.
fn peak_rss_kib(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    s.lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap()
}

/// Calls without the right token are refused before their message is
/// decoded (or even received): eight 60 MiB reports at once from a process
/// without it leave the coordinator's peak memory where it was. Before,
/// they raised it from 16 MB to 223 MB. (With the token, the same calls
/// raise the peak by several hundred MB: they are decoded, then refused as
/// not from a member.)
#[test]
fn calls_without_the_token_are_refused_before_their_messages_are_read() {
    use navthinker_proto::pb;
    let d = dir("memory");
    let mut c = start(&d.join("run"), 3, 1, &[]);
    let pid = c.child.id();
    let before = peak_rss_kib(pid);
    let rt =
        tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    rt.block_on(async {
        let cl = navthinker_proto::connect(&c.addr, Some("not the token".into())).await.unwrap();
        let image = pb::DepthImage { data: vec![7; 60 << 20], ..Default::default() };
        let big = pb::UpdateReport {
            messages: vec![pb::Metric::Depth(image).into()],
            ..Default::default()
        };
        let calls: Vec<_> = (0..8)
            .map(|_| {
                let (mut cl, big) = (cl.clone(), big.clone());
                tokio::spawn(async move { cl.report_update(big).await })
            })
            .collect();
        for call in calls {
            let e = call.await.unwrap().expect_err("no token");
            assert_eq!(e.code(), tonic::Code::Unauthenticated, "{}", e.message());
        }
    });
    let after = peak_rss_kib(pid);
    let _ = c.child.kill();
    let _ = c.child.wait();
    assert!(after < before + 32 * 1024, "the coordinator grew from {before} KiB to {after} KiB");
}
