//! `navthinker export`: a checkpoint's networks as safetensors with PyTorch's
//! names and layouts (`scripts/torch_policy.py` loads them), and optionally
//! the check data a port is verified against.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;
use navthinker_learner::export::{check_data, export_safetensors};

#[derive(Debug, Args)]
pub struct ExportArgs {
    /// The checkpoint (`ckpt-<update>.mcap`).
    #[arg(long)]
    checkpoint: PathBuf,
    /// The safetensors file to write.
    #[arg(long)]
    out: PathBuf,
    /// Also the frozen patch encoder and the world model (`encoder.*`, `world.*`), for methods that have them.
    #[arg(long)]
    world_model: bool,
    /// Also write fixed observations and the policy's outputs on them (JSON) here, for checking a port:
    /// `python scripts/torch_policy.py OUT --check FILE`.
    #[arg(long)]
    check_data: Option<PathBuf>,
    /// Robots in the check data (two steps each).
    #[arg(long, default_value_t = 4)]
    check_rows: usize,
    #[arg(long)]
    json: bool,
}

pub fn export(a: ExportArgs) -> Result<()> {
    if a.out.extension().and_then(|e| e.to_str()) != Some("safetensors") {
        bail!("--out {}: give a `.safetensors` file", a.out.display());
    }
    if !(1..=1024).contains(&a.check_rows) {
        bail!("--check-rows {}: give 1 to 1024", a.check_rows);
    }
    let (nets, cfg) = navthinker_train::load_checkpoint_agent(&a.checkpoint, &Default::default())
        .with_context(|| format!("loading {}", a.checkpoint.display()))?;
    let shape = cfg.obs_shape();
    let net = cfg.train.learner().networks(shape)?;
    let policy =
        if nets.ac.lookahead.is_some() { net.lookahead_policy() } else { net.policy.clone() };
    let e = &cfg.env;
    let update = navthinker_runfiles::checkpoint_update(&a.checkpoint)
        .map_or(String::new(), |u| u.to_string());
    let inputs = format!(
        "depth [n, 1, {s}, {s}]: metres / env.depth.max_depth ({m} m), clipped to [0, 1], a {f} deg square view; goal [n, 3]: (rho m, cos phi, sin phi) of the goal in the robot frame (phi counter-clockwise from the heading); prev_action [n]: 0 STOP, 1 MOVE_FORWARD, 2 TURN_LEFT, 3 TURN_RIGHT, 4 none (an episode start); state [n, state_size], reset where keep is 0",
        s = e.depth.resolution,
        m = e.depth.max_depth,
        f = e.depth.hfov_degrees
    );
    let config = cfg.to_toml()?;
    let meta = vec![
        ("method".to_string(), cfg.train.method.to_string()),
        ("update".to_string(), update),
        ("inputs".to_string(), inputs),
        ("config".to_string(), config),
    ];
    let summary = export_safetensors(&nets, &policy, a.world_model, &meta, &a.out)?;
    let check = match &a.check_data {
        Some(p) => {
            let v = check_data(&nets.ac.policy, e.depth.resolution, a.check_rows, 7, &nets.device);
            navthinker_runfiles::write_atomic(p, &serde_json::to_vec(&v)?)?;
            Some(p.display().to_string())
        }
        None => None,
    };
    let groups: std::collections::BTreeMap<&str, usize> =
        summary.names.iter().fold(Default::default(), |mut m, n| {
            *m.entry(n.split('.').next().unwrap_or("")).or_default() += 1;
            m
        });
    if a.json {
        println!(
            "{}",
            serde_json::json!({"out": a.out.display().to_string(), "method": cfg.train.method.to_string(), "tensors": summary.names.len(), "parameters": summary.parameters, "groups": groups, "names": summary.names, "check_data": check})
        );
    } else {
        println!(
            "{}: {} tensors, {} parameters ({})",
            a.out.display(),
            summary.names.len(),
            summary.parameters,
            groups.iter().map(|(k, v)| format!("{k}: {v}")).collect::<Vec<_>>().join(", ")
        );
        if let Some(c) = check {
            println!(
                "check data: {c} (python scripts/torch_policy.py {} --check {c})",
                a.out.display()
            );
        }
    }
    Ok(())
}
