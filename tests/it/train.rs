//! `navthinker train --in-process` (one process) end to end on `configs/smoke.toml`: every stage of
//! every method, MCAP metrics and checkpoints, resume with exact counters,
//! a corrupt checkpoint skipped, SIGTERM → checkpoint + exit 0, and
//! `navthinker eval --agent checkpoint:PATH`.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the test failing

use std::io::{BufRead, BufReader};
use std::process::Stdio;

use crate::common::{bin, checkpoints, exit_within, json_out, metrics, run, scratch, signal};
use nix::sys::signal::Signal;
use serde_json::Value;

fn dir(name: &str) -> crate::common::Scratch {
    scratch("train", name)
}

#[test]
fn navthinker_smoke_run_resume_and_eval() {
    let d = dir("navthinker");
    let rd = d.0.join("run");
    let rds = rd.to_str().unwrap();
    let o = json_out(&run(&[
        "train",
        "--in-process",
        "--config",
        "configs/smoke.toml",
        "--run-dir",
        rds,
        "--json",
    ]));
    assert_eq!(o["updates"], 3);
    assert_eq!(o["env_steps"], 48, "3 updates × 8 steps × 2 robots");
    assert_eq!(checkpoints(&rd), vec!["ckpt-2.mcap", "ckpt-3.mcap"]);
    assert!(rd.join("config.toml").exists() && rd.join("encoder.bpk").exists());
    let m = metrics(&rd.join("metrics.mcap"));
    let stats = &m["/train/stats"];
    assert_eq!(stats.len(), 3);
    for (i, s) in stats.iter().enumerate() {
        assert_eq!(s["update"], i as u64 + 1);
        assert_eq!(s["env_step"], 16 * (i as u64 + 1));
        for k in [
            "losses/policy",
            "losses/value",
            "losses/entropy",
            "losses/approx_kl",
            "losses/clipfrac",
            "losses/explained_variance",
            "charts/sps",
            "charts/lr",
            "worldmodel/latent",
        ] {
            assert!(s.get(k).is_some(), "missing {k} in {s}");
        }
        assert!(s["losses/entropy"].as_f64().unwrap() > 0.0);
    }
    // TrajR: the social term is a cost (never positive), and the outcome counts the updates where it was not 0.
    assert!(stats.iter().all(|s| s["charts/social_reward_mean"].as_f64().unwrap() <= 0.0));
    let nonzero = stats.iter().filter(|s| s["charts/social_reward_mean"] != 0.0).count();
    assert_eq!(
        o["traj_reward"],
        serde_json::json!({"nonzero_updates": nonzero, "updates": 3}),
        "{o}"
    );
    let warm = &m["/worldmodel/warmup"];
    assert!(warm.iter().any(|w| w["stage"] == "encoder_pretrain" && w["depth_l1"].is_number()));
    let wm = &m["/worldmodel/eval"];
    let held: Vec<&Value> = wm.iter().filter(|w| w.get("cos_sim").is_some()).collect();
    assert_eq!(held.len(), 3, "eval_every = 1");
    assert!(
        held.iter()
            .all(|w| w["held_out"] == true && w["cos_sim"].as_f64().unwrap().abs() <= 1.0 + 1e-6)
    );
    let img = &m["/images/predicted_depth"][0];
    assert_eq!(img["encoding"], "32FC1");
    assert_eq!(img["width"], 32);
    assert_eq!(img["data"].as_str().unwrap().len(), (32 * 32 * 4usize).div_ceil(3) * 4);
    assert!(!m["/eval/val"].is_empty());
    assert!(m.contains_key("/images/depth"));
    let im = &m["/worldmodel/imagined"];
    assert_eq!(im.len(), 3, "image_every = 1");
    assert_eq!(
        (im[0]["width"].as_u64(), im[0]["height"].as_u64()),
        (Some(5 * 32 + 4 * 2), Some(2 * 32 + 2))
    );

    // Resume: exact counters, metrics continue without duplicates.
    let o = json_out(&run(&["train", "--in-process", "--resume", rds, "--updates", "5", "--json"]));
    assert_eq!(o["updates"], 5);
    assert_eq!(o["env_steps"], 80);
    assert_eq!(checkpoints(&rd), vec!["ckpt-4.mcap", "ckpt-5.mcap"]);
    let m = metrics(&rd.join("metrics.mcap"));
    let ups: Vec<u64> = m["/train/stats"].iter().map(|s| s["update"].as_u64().unwrap()).collect();
    assert_eq!(ups, vec![1, 2, 3, 4, 5]);

    // A corrupt newest checkpoint is skipped with a warning.
    let newest = rd.join("checkpoints/ckpt-5.mcap");
    let mut b = std::fs::read(&newest).unwrap();
    let mid = b.len() / 2;
    b[mid] ^= 0x5a;
    std::fs::write(&newest, &b).unwrap();
    let o = run(&["train", "--in-process", "--resume", rds, "--updates", "6", "--json"]);
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("ckpt-5"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert_eq!(json_out(&o)["env_steps"], 96, "continued from update 4: 64 + 2 × 16");

    // The checkpoint as an agent, with the baselines' keys.
    let ck = rd.join("checkpoints/ckpt-6.mcap");
    let agent = format!("checkpoint:{}", ck.display());
    let ep = d.0.join("val.json.gz");
    run(&[
        "--config",
        "configs/smoke.toml",
        "episodes",
        "generate",
        "--family",
        "hm3d-like",
        "--split",
        "val",
        "--count",
        "2",
        "--seed",
        "5",
        "--out",
        ep.to_str().unwrap(),
    ]);
    let e =
        json_out(&run(&["eval", "--agent", &agent, "--episodes", ep.to_str().unwrap(), "--json"]));
    for k in ["sr", "spl", "psc", "h_coll", "t_sr", "t_spl"] {
        assert!(e[k].is_f64(), "missing {k} in {e}");
    }
    assert_eq!(e["episodes"], 2);
    // Multi-robot episodes: every robot runs the policy; team metrics are reported.
    let epm = d.0.join("multi.json.gz");
    run(&[
        "--config",
        "configs/smoke.toml",
        "episodes",
        "generate",
        "--family",
        "hm3d-like",
        "--split",
        "val",
        "--count",
        "2",
        "--robots",
        "2",
        "--seed",
        "5",
        "--out",
        epm.to_str().unwrap(),
    ]);
    let e =
        json_out(&run(&["eval", "--agent", &agent, "--episodes", epm.to_str().unwrap(), "--json"]));
    assert!(e["t_sr"].is_f64() && e["episodes"] == 2);

    // The world model on its policy's rollouts (Table V protocol), and its imagination as a picture.
    let w = json_out(&run(&[
        "wm-eval",
        "--checkpoint",
        ck.to_str().unwrap(),
        "--episodes",
        ep.to_str().unwrap(),
        "--json",
    ]));
    assert!(w["windows"].as_u64().unwrap() > 0, "{w}");
    for k in ["cos_sim", "cos_sim_copy", "depth_rmse", "depth_rmse_copy", "latent", "latent_copy"] {
        assert!(w[k].is_f64(), "missing {k} in {w}");
    }
    for k in ["ade", "fde", "ade_const_vel"] {
        assert!(w.get(k).is_some(), "missing {k} in {w}");
    }
    let per = w["per_action"].as_object().unwrap();
    assert_eq!(per.keys().collect::<Vec<_>>(), vec!["forward", "left", "right", "stop"]);
    assert_eq!(
        per.values().map(|m| m["windows"].as_u64().unwrap()).sum::<u64>(),
        w["windows"].as_u64().unwrap()
    );
    assert_eq!(w["settings"]["trajectory_targets"], "visible");
    let o = bin()
        .args(["wm-eval", "--checkpoint", ck.to_str().unwrap(), "--trajectory-targets", "some"])
        .output()
        .unwrap();
    assert!(
        !o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--trajectory-targets")
    );
    // A world model fitted offline on the checkpoint's rollouts: a report per eval point, then wm-eval's.
    let f = json_out(&run(&[
        "wm-fit",
        "--checkpoint",
        ck.to_str().unwrap(),
        "--train-episodes",
        "3",
        "--eval-episodes",
        "2",
        "--steps",
        "2",
        "--eval-every",
        "1",
        "--init",
        "fresh-transition",
        "--batch",
        "4",
        "--json",
    ]));
    let pts = f["points"].as_array().unwrap();
    assert_eq!(pts.iter().map(|p| p["step"].as_u64().unwrap()).collect::<Vec<_>>(), vec![0, 1, 2]);
    assert!(pts.iter().all(|p| p["eval"]["latent_copy"].as_f64().unwrap() > 0.0));
    assert!(
        f["train_windows"].as_u64().unwrap() > 0 && f["report"]["windows"].as_u64().unwrap() > 0,
        "{f}"
    );
    let o = bin()
        .args(["wm-fit", "--checkpoint", ck.to_str().unwrap(), "--init", "warm"])
        .output()
        .unwrap();
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--init"));
    let png = d.0.join("imagined.png");
    let im = json_out(&run(&[
        "imagine",
        "--checkpoint",
        ck.to_str().unwrap(),
        "--episodes",
        ep.to_str().unwrap(),
        "--step",
        "3",
        "--scale",
        "1",
        "--png",
        png.to_str().unwrap(),
        "--json",
    ]));
    assert_eq!(im["actions"].as_array().unwrap().len(), 4);
    let b = std::fs::read(&png).unwrap();
    assert_eq!(&b[..8], b"\x89PNG\r\n\x1a\n");
    // IHDR: width, height as big-endian u32 at bytes 16..24: 5 tiles of 32 with 2-pixel gaps, 2 rows.
    assert_eq!(u32::from_be_bytes(b[16..20].try_into().unwrap()), 5 * 32 + 4 * 2);
    assert_eq!(u32::from_be_bytes(b[20..24].try_into().unwrap()), 2 * 32 + 2);

    // Learning curves as a PNG.
    let png = d.0.join("curves.png");
    run(&[
        "plot",
        "--runs",
        rds,
        "--metric",
        "/train/stats:losses/entropy",
        "--out",
        png.to_str().unwrap(),
    ]);
    let b = std::fs::read(&png).unwrap();
    assert_eq!(&b[..8], b"\x89PNG\r\n\x1a\n");
    let o = bin()
        .args([
            "plot",
            "--runs",
            rds,
            "--metric",
            "/train/stats:no_such_field",
            "--out",
            png.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("no_such_field"));

    // An existing run is not overwritten by a fresh start.
    let o = bin()
        .args(["train", "--in-process", "--config", "configs/smoke.toml", "--run-dir", rds])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--resume"));
}

#[test]
fn the_other_methods_train_end_to_end() {
    for (m, extra) in [
        ("ppo", None),
        ("falcon", Some("losses/aux_count")),
        ("navthinker-base", Some("worldmodel/latent")),
        ("navthinker-lookahead", Some("worldmodel/latent")),
    ] {
        let d = dir(m);
        let rd = d.0.join("run");
        let method = format!("configs/methods/{m}.toml");
        let o = json_out(&run(&[
            "train",
            "--in-process",
            "--config",
            "configs/smoke.toml",
            "--config",
            &method,
            "--run-dir",
            rd.to_str().unwrap(),
            "--updates",
            "2",
            "--json",
        ]));
        assert_eq!(o["method"], m);
        assert_eq!(o["updates"], 2);
        assert!(o.get("traj_reward").is_none(), "{m} has no TrajR to count: {o}");
        let mm = metrics(&rd.join("metrics.mcap"));
        let s = &mm["/train/stats"][1];
        if let Some(k) = extra {
            assert!(s.get(k).is_some(), "{m}: missing {k} in {s}");
        }
        if m == "ppo" {
            assert!(s.get("worldmodel/latent").is_none());
            assert!(!rd.join("encoder.bpk").exists());
        }
        if m == "navthinker-lookahead" || m == "navthinker-base" {
            assert!(
                mm["/train/stats"].iter().all(|s| s["charts/social_reward_mean"] == 0.0),
                "{m} has no TrajR"
            );
        }
        if m == "navthinker-base" {
            // The world model trains and the auxiliary heads too; the policy takes no lookahead.
            assert!(rd.join("encoder.bpk").exists());
            assert!(s.get("losses/aux_count").is_some(), "{s}");
        }
    }
}

#[test]
fn multi_robot_episodes_train_and_report_team_metrics() {
    let d = dir("multi");
    let rd = d.0.join("run");
    let o = bin()
        .args([
            "train",
            "--in-process",
            "--config",
            "configs/smoke.toml",
            "--run-dir",
            rd.to_str().unwrap(),
            "--updates",
            "1",
            "--json",
        ])
        .env("NAVTHINKER__TRAIN__EPISODES__TRAIN", "default:hm3d-like/train-multi")
        .env("NAVTHINKER__TRAIN__EPISODES__VAL", "default:hm3d-like/val-multi")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(json_out(&o)["env_steps"], 8 * 2 * 3, "8 steps × 2 envs × 3 robots");
    let m = metrics(&rd.join("metrics.mcap"));
    assert!(m["/eval/val"][0].get("t_sr").is_some());
    assert!(m["/train/episodes"].iter().all(|e| e["robots"].as_array().unwrap().len() == 3));
}

#[test]
fn sigterm_writes_a_checkpoint_and_exits_zero() {
    let d = dir("sigterm");
    let rd = d.0.join("run");
    let mut child = bin()
        .args([
            "train",
            "--in-process",
            "--config",
            "configs/smoke.toml",
            "--config",
            "configs/methods/ppo.toml",
            "--run-dir",
            rd.to_str().unwrap(),
            "--updates",
            "100000",
        ])
        .env("RUST_LOG", "navthinker_train=info")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Wait (blocking on the log, no polling) until the first update is done.
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    for l in lines.by_ref() {
        if l.unwrap().contains("update 1 done") {
            break;
        }
    }
    signal(child.id(), Signal::SIGTERM);
    for _ in lines {}
    let status = child.wait().unwrap();
    assert!(status.success(), "{status}");
    let cks = checkpoints(&rd);
    assert!(!cks.is_empty() && !cks.iter().any(|c| c.ends_with(".tmp")), "{cks:?}");
    // The run resumes from it.
    let o = json_out(&run(&[
        "train",
        "--in-process",
        "--resume",
        rd.to_str().unwrap(),
        "--updates",
        "1",
        "--json",
    ]));
    assert!(o["updates"].as_u64().unwrap() >= 1);
}

#[test]
fn sigterm_in_the_warm_up_stops_at_once() {
    let d = dir("sigterm-warmup");
    let rd = d.0.join("run");
    // A world-model warm-up of a million updates: only a stop ends it.
    let mut child = bin()
        .args([
            "train",
            "--in-process",
            "--config",
            "configs/smoke.toml",
            "--run-dir",
            rd.to_str().unwrap(),
            "--json",
        ])
        .env("NAVTHINKER__TRAIN__WORLD_MODEL__WARMUP_UPDATES", "1000000")
        .env("RUST_LOG", "navthinker_train=info")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines().map_while(Result::ok);
    assert!(
        lines.any(|l| l.contains("encoder pre-trained")),
        "the encoder's pre-training never ended"
    );
    let drain = std::thread::spawn(move || lines.collect::<Vec<_>>());
    signal(child.id(), Signal::SIGTERM);
    let status = exit_within(&mut child, 60, "the training");
    let log = drain.join().unwrap();
    assert!(status.success(), "{status}: {log:?}");
    assert!(log.iter().any(|l| l.contains("stopped during the world model's warm-up")), "{log:?}");
    let mut out = String::new();
    std::io::Read::read_to_string(&mut child.stdout.take().unwrap(), &mut out).unwrap();
    let o: Value = serde_json::from_str(out.lines().last().unwrap_or_default())
        .unwrap_or_else(|e| panic!("{e}: {out}"));
    assert_eq!((o["interrupted"].as_bool(), o["updates"].as_u64()), (Some(true), Some(0)), "{o}");
    assert!(checkpoints(&rd).is_empty(), "nothing was trained, nothing is checkpointed");
}

#[test]
fn the_paper_configuration_builds_and_takes_an_update() {
    let d = dir("paper");
    let rd = d.0.join("run");
    // configs/paper.toml as it is (256² depth, ResNet-50 base 32, a 2-layer
    // LSTM of 512, the default world model), on a budget of one tiny update.
    let tiny = d.0.join("tiny.toml");
    std::fs::write(
        &tiny,
        "[env.robot]\nmax_steps = 12\n[train]\nnum_envs = 1\n[train.episodes]\nmax_geodesic = 2.0\ntrain_count = 2\nval_count = 1\n\
         [train.ppo]\nnum_steps = 3\nminibatches = 1\n[train.encoder]\nframes = 4\nsteps = 1\nbatch = 2\n\
         [train.world_model]\nreplay_capacity = 64\nwarmup_steps = 4\nwarmup_updates = 1\nupdates_per_ppo_update = 1\nbatch = 1\neval_every = 1\neval_windows = 1\n\
         [train.eval]\nevery = 0\n[train.checkpoint]\nevery = 1\n[train.log]\nimage_every = 0\nprogress = false\n",
    )
    .unwrap();
    let o = json_out(&run(&[
        "train",
        "--in-process",
        "--config",
        "configs/paper.toml",
        "--config",
        tiny.to_str().unwrap(),
        "--run-dir",
        rd.to_str().unwrap(),
        "--updates",
        "1",
        "--json",
    ]));
    assert_eq!(o["updates"], 1);
    let cfg = std::fs::read_to_string(rd.join("config.toml")).unwrap();
    for k in [
        "policy_backbone = \"resnet50\"",
        "policy_rnn = \"lstm\"",
        "policy_rnn_layers = 2",
        "resolution = 256",
    ] {
        assert!(cfg.contains(k), "{k} not in the run's config");
    }
    // ResNet-50 (base 32) and two LSTM layers of 512: tens of MB of weights, not the CPU default's few.
    let ck = rd.join("checkpoints/ckpt-1.mcap");
    let size = std::fs::metadata(&ck).unwrap().len();
    assert!(size > 20_000_000, "checkpoint of {size} bytes");
}

/// `trajectory_conditioning = "state-goal"` (NavThinker's release's head):
/// it trains with TrajR, the checkpoint keeps it, and an evaluation, its
/// Foxglove replay and wm-eval give it the episode's human states.
#[test]
fn the_state_goal_trajectory_head_trains_and_evaluates() {
    let d = dir("state-goal");
    let rd = d.0.join("run");
    let o = json_out(&run(&[
        "train",
        "--in-process",
        "--config",
        "configs/smoke.toml",
        "--config",
        "configs/methods/navthinker-state-goal.toml",
        "--run-dir",
        rd.to_str().unwrap(),
        "--updates",
        "2",
        "--json",
    ]));
    assert_eq!((o["method"].as_str(), o["updates"].as_u64()), (Some("navthinker"), Some(2)), "{o}");
    assert_eq!(o["traj_reward"]["updates"], 2, "{o}");
    let stored = std::fs::read_to_string(rd.join("config.toml")).unwrap();
    assert!(stored.contains("trajectory_conditioning = \"state-goal\""), "{stored}");
    let ck = rd.join("checkpoints/ckpt-2.mcap");
    let agent = format!("checkpoint:{}", ck.display());
    let ep = d.0.join("val.json.gz");
    run(&[
        "--config",
        "configs/smoke.toml",
        "episodes",
        "generate",
        "--family",
        "hm3d-like",
        "--split",
        "val",
        "--count",
        "2",
        "--seed",
        "5",
        "--out",
        ep.to_str().unwrap(),
    ]);
    let mc = d.0.join("mcap");
    let e = json_out(&run(&[
        "eval",
        "--agent",
        &agent,
        "--episodes",
        ep.to_str().unwrap(),
        "--mcap",
        mc.to_str().unwrap(),
        "--mcap-episodes",
        "1",
        "--json",
    ]));
    assert_eq!(e["episodes"], 2, "{e}");
    let replays: Vec<_> =
        walk(&mc).into_iter().filter(|p| p.extension().is_some_and(|x| x == "mcap")).collect();
    assert_eq!(replays.len(), 1, "{replays:?}");
    let (_, other) = crate::common::messages(&replays[0]);
    assert!(
        other.get("/predicted/humans").is_some_and(|&n| n > 0),
        "the conditioned head's predictions are drawn: {other:?}"
    );
    // Every human as a target, so the smoke episodes have some in every window.
    let w = json_out(&run(&[
        "wm-eval",
        "--checkpoint",
        ck.to_str().unwrap(),
        "--episodes",
        ep.to_str().unwrap(),
        "--trajectory-targets",
        "all",
        "--json",
    ]));
    assert_eq!(w["settings"]["trajectory_conditioning"], "state-goal", "{w}");
    assert!(
        w["trajectory_points"].as_u64().unwrap() > 0
            && w["ade"].as_f64().is_some_and(f64::is_finite),
        "{w}"
    );
}

/// Every file under `dir`.
fn walk(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() { out.extend(walk(&p)) } else { out.push(p) }
    }
    out
}
