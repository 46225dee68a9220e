//! The `navthinker` binary end to end: outputs, and bad input rejected with
//! a clear error, a non-zero exit code and nothing half-written.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the test failing

use crate::common::{bin, output, p, scratch, stderr};

fn dir(name: &str) -> crate::common::Scratch {
    scratch("cli", name)
}

#[test]
fn generate_then_eval_prints_json_metrics() {
    let d = dir("eval");
    let f = d.join("ep.json.gz");
    let o = output(&[
        "episodes",
        "generate",
        "--family",
        "hm3d-like",
        "--split",
        "val",
        "--count",
        "6",
        "--seed",
        "4",
        "--out",
        p(&f),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let again = d.join("ep2.json.gz");
    let o = output(&[
        "episodes",
        "generate",
        "--family",
        "hm3d-like",
        "--split",
        "val",
        "--count",
        "6",
        "--seed",
        "4",
        "--out",
        p(&again),
    ]);
    assert!(o.status.success());
    assert_eq!(
        std::fs::read(&f).unwrap(),
        std::fs::read(&again).unwrap(),
        "same seed, different bytes"
    );
    let viz = d.join("viz");
    let o = output(&["eval", "--agent", "astar", "--episodes", p(&f), "--json", "--viz", p(&viz)]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("one JSON object");
    for k in ["sr", "spl", "psc", "h_coll", "t_sr", "t_spl"] {
        let x = v[k].as_f64().unwrap_or(-1.0);
        assert!((0.0..=1.0).contains(&x), "{k} = {x}");
    }
    assert_eq!(v["episodes"], 6);
    assert_eq!(std::fs::read_dir(viz.join("astar")).unwrap().count(), 6);
    // The text table for two agents.
    let o = output(&["eval", "--agent", "astar,random", "--episodes", p(&f)]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success() && out.contains("H-Coll") && out.contains("random"), "{out}");
}

#[test]
fn bad_episode_files_are_rejected_by_name() {
    let d = dir("bad");
    let f = d.join("trunc.json.gz");
    let o = output(&[
        "episodes",
        "generate",
        "--family",
        "hm3d-like",
        "--split",
        "val",
        "--count",
        "3",
        "--out",
        p(&f),
    ]);
    assert!(o.status.success());
    let b = std::fs::read(&f).unwrap();
    std::fs::write(&f, &b[..b.len() / 2]).unwrap();
    let o = output(&["eval", "--agent", "astar", "--episodes", p(&f)]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(e.contains("trunc.json.gz") && !e.contains("panicked"), "{e}");
    let g = d.join("field.json");
    std::fs::write(&g, r#"{"episodes":[{"episode_id":"0","scene_id":"hm3d-like/val/0","start_position":[1,0,"x"],"start_rotation":[0,0,0,1],"goals":[{"position":[1,0,1]}],"info":{"geodesic_distance":1}}]}"#).unwrap();
    let e = stderr(&output(&["eval", "--agent", "astar", "--episodes", p(&g)]));
    assert!(e.contains("field.json") && e.contains("episodes[0].start_position"), "{e}");
    // A start inside a wall: named, not a panic.
    let w = d.join("wall.json");
    std::fs::write(&w, r#"{"episodes":[{"episode_id":"7","scene_id":"hm3d-like/val/0","start_position":[0.01,0,-0.01],"start_rotation":[0,0,0,1],"goals":[{"position":[1,0,-1]}],"info":{"geodesic_distance":1}}]}"#).unwrap();
    let o = output(&["eval", "--agent", "astar", "--episodes", p(&w)]);
    let e = stderr(&o);
    assert!(
        !o.status.success() && e.contains("episode 7") && e.contains("not on the navigable floor"),
        "{e}"
    );
}

#[test]
fn scene_export_writes_obj_and_ros_map() {
    let d = dir("export");
    let (obj, yaml) = (d.join("s.obj"), d.join("s.yaml"));
    let o = output(&[
        "scene",
        "export",
        "--family",
        "mp3d-like",
        "--split",
        "test",
        "--index",
        "2",
        "--obj",
        p(&obj),
        "--map",
        p(&yaml),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = std::fs::read_to_string(&obj).unwrap();
    assert!(text.lines().filter(|l| l.starts_with("v ")).count() > 100);
    assert!(text.lines().any(|l| l.starts_with("f ")));
    let y = std::fs::read_to_string(&yaml).unwrap();
    assert!(
        y.contains("image: s.pgm") && y.contains("resolution: 0.05") && y.contains("origin:"),
        "{y}"
    );
    assert!(std::fs::read(d.join("s.pgm")).unwrap().starts_with(b"P5"));
    let e = stderr(&output(&[
        "scene",
        "export",
        "--family",
        "gibson",
        "--split",
        "val",
        "--index",
        "0",
        "--obj",
        p(&d.join("g.obj")),
    ]));
    assert!(e.contains("unknown scene family `gibson`"), "{e}");
    assert!(!d.join("g.obj").exists());
}

/// The shared test assets beside the repository (`../shared/data/`), when present.
fn shared(rel: &str) -> Option<std::path::PathBuf> {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data").join(rel);
    if p.exists() {
        Some(p)
    } else {
        eprintln!("skipped: {} is not present", p.display());
        None
    }
}

#[test]
fn scene_import_writes_the_world_mesh_and_its_floor_and_bench_render_times_it() {
    let (Some(ply), Some(meshopt)) =
        (shared("scenes/van-gogh-room.mesh.ply"), shared("scenes/dream-apartment.glb"))
    else {
        return;
    };
    let d = dir("import");
    let out = d.join("van-gogh");
    let o = output(&["scene", "import", "--mesh", p(&ply), "--out", p(&out)]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("up z (detected") && text.contains("floor at") && text.contains("(chosen)"),
        "{text}"
    );
    for f in ["scene.json", "mesh.ply", "floor.yaml", "floor.pgm"] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("scene.json")).unwrap()).unwrap();
    assert_eq!(info["triangles"], 11_272);
    // Into the same directory again: refused, the first import untouched.
    let o = output(&["scene", "import", "--mesh", p(&ply), "--out", p(&out)]);
    assert!(!o.status.success() && stderr(&o).contains("not empty"), "{}", stderr(&o));
    // A meshopt-compressed GLB: refused by name, nothing written.
    let o = output(&["scene", "import", "--mesh", p(&meshopt), "--out", p(&d.join("apt"))]);
    assert!(
        !o.status.success() && stderr(&o).contains("EXT_meshopt_compression"),
        "{}",
        stderr(&o)
    );
    assert!(!d.join("apt").exists());
    // A depth frame of the imported scene at a habitat-sim episode start (Habitat (4.04, 0.18, -0.24) is world (4.04, 0.24)).
    let npy = d.join("vg.npy");
    let o = output(&[
        "render",
        "--imported",
        p(&out),
        "--pose",
        "4.04,0.24,3.0",
        "--resolution",
        "32",
        "--npy",
        p(&npy),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(std::fs::read(&npy).unwrap().starts_with(b"\x93NUMPY"));
    let o = output(&[
        "render",
        "--imported",
        p(&out),
        "--pose",
        "100,100,0",
        "--npy",
        p(&d.join("x.npy")),
    ]);
    assert!(!o.status.success() && stderr(&o).contains("outside the map"), "{}", stderr(&o));
    let o = output(&[
        "render",
        "--imported",
        p(&out),
        "--family",
        "hm3d-like",
        "--pose",
        "1,1,0",
        "--npy",
        p(&d.join("x.npy")),
    ]);
    assert!(!o.status.success(), "--imported with --family must be refused");
    // The imported mesh times in bench render.
    let o = output(&[
        "bench",
        "render",
        "--scene",
        p(&out.join("mesh.ply")),
        "--resolutions",
        "32",
        "--poses",
        "4",
        "--repeats",
        "1",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(r["triangles"], 11_272);
    assert!(r["rows"][0]["frames_per_s"].as_f64().unwrap() > 0.0);
}

/// A Habitat PointNav file on its scene, found through `--scene-dir`; then a
/// scene imported, episodes drawn on it, evaluated, described and trained on.
#[test]
fn episodes_on_scene_files_evaluate_and_train() {
    let (Some(scenes), Some(habitat)) =
        (shared("scenes"), shared("habitat/van-gogh-room_pointnav_from_golden.json.gz"))
    else {
        return;
    };
    let o = output(&[
        "--config",
        "configs/habitat-pointnav.toml",
        "eval",
        "--agent",
        "astar",
        "--episodes",
        p(&habitat),
        "--scene-dir",
        p(&scenes),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    // 21 episodes: 10 with several goals (one of them unreachable), 2 between the floor and the bed
    // top (unreachable in Habitat too), 8 on the floor and 1 on the bed.
    assert_eq!(
        (v["episodes"].as_u64(), v["settings"]["skipped"].as_array().map(Vec::len)),
        (Some(9), Some(12)),
        "{v}"
    );
    assert!(v["sr"].as_f64().unwrap() >= 0.85, "{v}");
    assert!(
        stderr(&o).contains("van-gogh-room.mesh.ply"),
        "the scene file used is said: {}",
        stderr(&o)
    );
    // The same file trained on through a coordinator and a worker: `--scene-dir`
    // reaches the processes the launcher starts.
    let run = dir("scene-dir-cluster").join("run");
    let o = bin()
        .args(["--config", "configs/smoke.toml", "--scene-dir", p(&scenes), "train"])
        .args(["--run-dir", p(&run), "--updates", "1", "--workers", "1", "--json"])
        .env("NAVTHINKER__TRAIN__EPISODES__TRAIN", p(&habitat))
        .env("NAVTHINKER__TRAIN__EPISODES__VAL", p(&habitat))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(run.join("checkpoints/ckpt-1.mcap").is_file());
    // Without the scene directory the file is not found, and the error says where it looked.
    let o = output(&["eval", "--agent", "astar", "--episodes", p(&habitat)]);
    assert!(
        !o.status.success()
            && stderr(&o).contains("van-gogh-room.glb")
            && stderr(&o).contains("--scene-dir"),
        "{}",
        stderr(&o)
    );

    let d = dir("scene-files");
    let out = d.join("van-gogh");
    let o = output(&[
        "scene",
        "import",
        "--mesh",
        p(&scenes.join("van-gogh-room.mesh.ply")),
        "--out",
        p(&out),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = output(&["scene", "stats", "--scene", p(&out), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let st: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(
        st["robot_navigable_m2"].as_f64().unwrap() > 1.0 && st["renderer"] == "mesh ray caster",
        "{st}"
    );
    let obj = d.join("vg.obj");
    let o = output(&["scene", "export", "--scene", p(&out), "--obj", p(&obj)]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        std::fs::read_to_string(&obj).unwrap().lines().filter(|l| l.starts_with("f ")).count(),
        11_272
    );
    let (train, val) = (d.join("train.json.gz"), d.join("val.json.gz"));
    for (f, n, seed) in [(&train, "12", "1"), (&val, "3", "2")] {
        let o = output(&[
            "--config",
            "configs/smoke.toml",
            "episodes",
            "generate",
            "--scene",
            p(&out),
            "--count",
            n,
            "--seed",
            seed,
            "--out",
            p(f),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
    }
    let o = output(&[
        "--config",
        "configs/smoke.toml",
        "eval",
        "--agent",
        "orca",
        "--episodes",
        p(&train),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(
        (v["episodes"].as_u64(), v["settings"]["skipped"].as_array().map(Vec::len)),
        (Some(12), Some(0)),
        "{v}"
    );
    let run = d.join("run");
    let o = bin()
        .args([
            "train",
            "--config",
            "configs/smoke.toml",
            "--run-dir",
            p(&run),
            "--updates",
            "1",
            "--workers",
            "1",
            "--json",
        ])
        .env("NAVTHINKER__TRAIN__EPISODES__TRAIN", p(&train))
        .env("NAVTHINKER__TRAIN__EPISODES__VAL", p(&val))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(run.join("checkpoints/ckpt-1.mcap").is_file());
    // A file none of whose episodes can be placed: an error naming it and why, for eval and train alike.
    let off = d.join("off.json");
    let ep = format!(
        r#"{{"episodes":[{{"episode_id":"far","scene_id":"{}","start_position":[50,0,-50],"start_rotation":[0,0,0,1],"goals":[{{"position":[51,0,-50]}}],"info":{{}}}}]}}"#,
        p(&out)
    );
    std::fs::write(&off, ep).unwrap();
    let o = output(&["eval", "--agent", "astar", "--episodes", p(&off)]);
    let e = stderr(&o);
    assert!(
        !o.status.success()
            && e.contains("off.json")
            && e.contains("none of its 1 episodes")
            && e.contains("far"),
        "{e}"
    );
}

#[test]
fn render_writes_npy_and_png_and_rejects_poses_outside_the_map() {
    let d = dir("render");
    let (npy, png) = (d.join("d.npy"), d.join("d.png"));
    // Find a free pose: the centre of a room of scene hm3d-like/val/1 via its exported map is overkill;
    // walk a diagonal until the binary accepts one.
    let mut ok = None;
    for k in 1..40 {
        let x = 0.3 * k as f32;
        let pose = format!("{x},{x},0.5");
        let o = output(&[
            "render",
            "--family",
            "hm3d-like",
            "--split",
            "val",
            "--index",
            "1",
            "--pose",
            &pose,
            "--resolution",
            "64",
            "--npy",
            p(&npy),
            "--png",
            p(&png),
        ]);
        if o.status.success() {
            ok = Some(pose);
            break;
        }
    }
    assert!(ok.is_some(), "no free pose found on the diagonal");
    let b = std::fs::read(&npy).unwrap();
    assert!(b.starts_with(b"\x93NUMPY"));
    let header = String::from_utf8_lossy(&b[10..128]);
    let shape = header.replace(' ', "");
    assert!(
        (shape.contains("'shape':(64,64)") || shape.contains("'shape':(64,64,)"))
            && header.contains("<f4"),
        "{header}"
    );
    let header_len = 10 + u16::from_le_bytes([b[8], b[9]]) as usize;
    assert_eq!(b.len() - header_len, 64 * 64 * 4);
    assert!(std::fs::read(&png).unwrap().starts_with(b"\x89PNG"));
    let out = d.join("never.npy");
    let o = output(&[
        "render",
        "--family",
        "hm3d-like",
        "--split",
        "val",
        "--index",
        "1",
        "--pose",
        "-50,3,0",
        "--npy",
        p(&out),
    ]);
    assert!(!o.status.success() && stderr(&o).contains("outside the map"), "{}", stderr(&o));
    assert!(!out.exists(), "a file was written for a rejected pose");
    let o = output(&[
        "render",
        "--family",
        "hm3d-like",
        "--split",
        "val",
        "--index",
        "1",
        "--pose",
        "1,2",
        "--npy",
        p(&out),
    ]);
    assert!(!o.status.success() && stderr(&o).contains("--pose"));
}

#[test]
fn bad_configs_name_the_field() {
    let d = dir("cfg");
    let c = d.join("c.toml");
    std::fs::write(&c, "[env.depth]\nresolution = 8\n").unwrap();
    let o = output(&["--config", p(&c), "scene", "stats", "--family", "hm3d-like", "--count", "1"]);
    assert!(!o.status.success() && stderr(&o).contains("env.depth.resolution"), "{}", stderr(&o));
    let o = bin()
        .args(["scene", "stats", "--family", "hm3d-like", "--count", "1"])
        .env("NAVTHINKER__ENV__ROBOT__RADIUS", "-2")
        .output()
        .unwrap();
    assert!(!o.status.success() && stderr(&o).contains("env.robot.radius"), "{}", stderr(&o));
    let o = output(&[
        "--config",
        p(&d.join("missing.toml")),
        "scene",
        "stats",
        "--family",
        "hm3d-like",
    ]);
    assert!(!o.status.success() && stderr(&o).contains("missing.toml"));
}

#[test]
fn bench_model_rejects_unknown_and_unbuilt_backends() {
    let o = output(&["bench", "model", "--backend", "metal"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("unknown backend `metal`"), "{}", stderr(&o));
    if !cfg!(feature = "tch") {
        let o = output(&["bench", "model", "--backend", "tch"]);
        assert!(!o.status.success());
        assert!(stderr(&o).contains("--features tch"), "{}", stderr(&o));
    }
    let o = output(&["bench", "model", "--iters", "0"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--iters"), "{}", stderr(&o));
}

#[test]
fn bench_model_times_the_configured_networks_on_request() {
    // smoke.toml's networks (32² depth, 32-wide policy) instead of the fixed 64×64 ones.
    let o = output(&[
        "--config",
        "configs/smoke.toml",
        "bench",
        "model",
        "--train-model",
        "--iters",
        "1",
        "--warmup",
        "0",
        "--train-envs",
        "1",
        "--wm-batch",
        "1",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["resolution"], 32);
    assert_eq!(v["policy_train_batch"], 32);
    // The fixed default lookahead policy has 4.15 M parameters; smoke's 32-wide recurrent core far fewer.
    assert!(v["params"]["policy"].as_u64().unwrap() < 3_000_000, "{v}");
    assert!(v["policy_train_ms"].as_f64().unwrap() > 0.0);
}

/// `bench train` times real updates after the warm-up: its robot-steps per
/// update are the configuration's (2 envs × 8 steps in smoke.toml), the
/// breakdown has every piece, and the pieces fit inside the update. The
/// parameter hash it prints is the same for the same configuration (the
/// check that a speed change left results alone), and filling the scene
/// caches first does not change it.
#[test]
fn bench_train_times_updates_and_breaks_them_down() {
    let run = |extra: &[&str]| {
        let mut args =
            vec!["--config", "configs/smoke.toml", "bench", "train", "--updates", "2", "--json"];
        args.extend_from_slice(extra);
        let o = crate::common::succeed(bin().env("RAYON_NUM_THREADS", "2").args(&args));
        serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap()
    };
    let v = run(&[]);
    let (again, cold) = (run(&[]), run(&["--cold-caches"]));
    let hash = v["param_hash"].as_str().unwrap();
    assert_eq!(hash.len(), 16, "{v}");
    assert_eq!(again["param_hash"].as_str(), Some(hash));
    assert_eq!(cold["param_hash"].as_str(), Some(hash));
    assert_eq!(
        (v["warm_caches"].as_bool(), cold["warm_caches"].as_bool()),
        (Some(true), Some(false))
    );
    assert!(v["bound_sps"].as_f64().unwrap() > 0.0, "{v}");
    for k in ["env", "acting", "ppo_update", "world_model_update"] {
        assert!(v["bound"][k].as_f64().is_some_and(|x| x >= 0.0), "{k}: {v}");
    }
    assert_eq!(
        (v["updates"].as_u64(), v["robot_steps_per_update"].as_f64(), v["method"].as_str()),
        (Some(2), Some(16.0), Some("navthinker"))
    );
    assert!(v["sps"].as_f64().unwrap() > 0.0);
    let b = &v["breakdown"];
    for k in [
        "update",
        "collect",
        "env",
        "policy_acting",
        "world_model_acting",
        "ppo_update",
        "world_model_update",
        "other",
    ] {
        assert!(b[k].as_f64().is_some_and(|x| x >= 0.0), "{k}: {b}");
    }
    let f = |k: &str| b[k].as_f64().unwrap();
    assert!(
        f("collect") + f("ppo_update") + f("world_model_update") <= f("update") * 1.05 + 1e-3,
        "{b}"
    );
    assert!(
        f("env") + f("policy_acting") + f("world_model_acting") <= f("collect") * 1.05 + 1e-3,
        "{b}"
    );
    let o = output(&["bench", "train", "--updates", "0"]);
    assert!(!o.status.success() && stderr(&o).contains("--updates"), "{}", stderr(&o));
    let o = output(&["bench", "train", "--method", "nope"]);
    assert!(!o.status.success() && stderr(&o).contains("--method"), "{}", stderr(&o));
}

/// `calibrate` puts each baseline's summary beside the paper's row: the
/// difference is ours minus the paper's, the verdict follows the
/// tolerances, a set without a paper row says so, and bad sets are named.
#[test]
fn calibrate_compares_the_baselines_with_the_paper_rows() {
    let o = crate::common::succeed(bin().args([
        "calibrate",
        "--episodes",
        "default:hm3d-like/val,default:mp3d-like/val-multi",
        "--count",
        "6",
        "--seed",
        "7",
        "--json",
    ]));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let rows = v["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 4, "{v}");
    let agents: Vec<&str> = rows.iter().map(|r| r["agent"].as_str().unwrap()).collect();
    assert_eq!(agents, ["astar", "orca", "astar", "orca"]);
    for r in &rows[..2] {
        assert_eq!(
            (r["episodes"].as_u64(), r["robots"].as_u64(), r["seed"].as_u64()),
            (Some(6), Some(1), Some(7)),
            "{r}"
        );
        for k in ["sr", "spl", "psc", "h_coll"] {
            let (ours, paper, diff) = (
                r["ours"][k].as_f64().unwrap(),
                r["paper"][k].as_f64().unwrap(),
                r["diff"][k].as_f64().unwrap(),
            );
            assert!((ours - paper - diff).abs() < 1e-9, "{k}: {r}");
        }
        let d = |k: &str| r["diff"][k].as_f64().unwrap().abs();
        let within =
            d("sr") <= 0.05 + 1e-9 && d("h_coll") <= 0.05 + 1e-9 && d("psc") <= 0.03 + 1e-9;
        assert_eq!(r["within"].as_bool(), Some(within), "{r}");
    }
    assert_eq!(rows[0]["paper"]["sr"].as_f64(), Some(0.4481));
    // mp3d-like multi-robot: the paper has no such row.
    assert!(rows[2]["paper"].is_null() && rows[2]["within"] == false, "{}", rows[2]);
    assert_eq!(v["rows_with_paper"].as_u64(), Some(2));
    let o = output(&["calibrate", "--episodes", "missing-file.json.gz"]);
    assert!(!o.status.success() && stderr(&o).contains("missing-file.json.gz"), "{}", stderr(&o));
    let o = output(&["calibrate", "--episodes", "default:nope"]);
    assert!(!o.status.success() && stderr(&o).contains("unknown default set"), "{}", stderr(&o));
}

#[test]
fn config_show_resolves_the_layers_and_names_where_each_value_came_from() {
    let o =
        output(&["--config", "configs/smoke.toml", "--set", "train.ppo.lr=1e-4", "config", "show"]);
    let text = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(text.contains("lr = 0.0001") && text.contains("num_envs = 2"), "{text}");
    let o = output(&[
        "--config",
        "configs/smoke.toml",
        "--set",
        "train.ppo.lr=1e-4",
        "config",
        "show",
        "--explain",
    ]);
    let text = String::from_utf8_lossy(&o.stdout).to_string();
    let has =
        |start: &str, end: &str| text.lines().any(|l| l.starts_with(start) && l.ends_with(end));
    assert!(has("lr = 0.0001 ", "# --set train.ppo.lr=1e-4"), "{text}");
    assert!(has("num_envs = 2 ", "# configs/smoke.toml"), "{text}");
    assert!(has("gamma = 0.99 ", "# configs/default.toml (embedded)"), "{text}");
    // An environment variable after the --set wins, and its bad value is blamed on it by name.
    let o = bin()
        .args(["--set", "train.ppo.lr=1e-4", "config", "show", "--explain"])
        .env("NAVTHINKER__TRAIN__PPO__LR", "0.002")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(
        text.lines()
            .any(|l| l.starts_with("lr = 0.002") && l.ends_with("# $NAVTHINKER__TRAIN__PPO__LR")),
        "{text}"
    );
    let o =
        bin().args(["config", "show"]).env("NAVTHINKER__TRAIN__NUM_ENVS", "0").output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(
        !o.status.success()
            && e.contains("($NAVTHINKER__TRAIN__NUM_ENVS)")
            && e.contains("train.num_envs"),
        "{e}"
    );
    let o = bin().args(["--set", "train.ppo.lrr=1", "config", "show"]).output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(
        !o.status.success()
            && e.contains("(--set train.ppo.lrr=1)")
            && e.contains("unknown field `lrr`"),
        "{e}"
    );
}
