//! A run's curves from its `metrics.mcap` (the messages of a topic, the
//! points of one field with redone updates dropped, the run's label): what
//! `plot` and `report` share. Their charts draw with the experiment crate's
//! embedded font (re-exported here).

use anyhow::{Context, Result};
use serde_json::Value;

/// `(env_step, value)` points of `field` on `topic` in a run's metrics. A
/// message of a newer `cluster/timeline`, or of an update before one
/// already read, starts over from its update (a cluster that went back to
/// an older checkpoint redid those updates): the abandoned points are dropped.
pub fn series(run: &std::path::Path, topic: &str, field: &str) -> Result<Vec<(f64, f64)>> {
    Ok(series_of(&messages(run, &[topic])?.remove(topic).unwrap_or_default(), field))
}

/// Every JSON message of `topics` in a run's metrics, per topic in log order (of a
/// run still writing: up to its last finished chunk).
pub fn messages(
    run: &std::path::Path,
    topics: &[&str],
) -> Result<std::collections::BTreeMap<String, Vec<Value>>> {
    let p = run.join("metrics.mcap");
    let bytes = std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?;
    let mut out: std::collections::BTreeMap<String, Vec<Value>> = Default::default();
    for m in mcap::MessageStream::new(&bytes)
        .with_context(|| format!("{}: not an MCAP file", p.display()))?
    {
        let m = match m {
            Ok(m) => m,
            // A run still writing: its last chunk is not finished; read what is.
            Err(mcap::McapError::UnexpectedEof) => {
                eprintln!(
                    "note: {} ends mid-record (a run still writing?): read up to its last finished chunk",
                    p.display()
                );
                break;
            }
            Err(e) => return Err(e).with_context(|| format!("reading {}", p.display())),
        };
        let topic = m.channel.topic.as_str();
        if !topics.contains(&topic) {
            continue;
        }
        let v: Value = serde_json::from_slice(&m.data)
            .with_context(|| format!("{}: a message on {topic} is not JSON", p.display()))?;
        out.entry(topic.to_string()).or_default().push(v);
    }
    Ok(out)
}

/// `(env_step, value)` points of `field` in one topic's messages, with the
/// abandoned points of redone updates dropped (see [`series`]).
pub fn series_of(msgs: &[Value], field: &str) -> Vec<(f64, f64)> {
    let mut pts = Vec::new();
    let (mut last_update, mut current_timeline) = (None, 0u64);
    for v in msgs {
        let update = v.get("update").and_then(Value::as_u64);
        let timeline = v.get("cluster/timeline").and_then(Value::as_u64);
        if let Some(u) = update {
            // A newer timeline, or an update before one already read: the points from here on were abandoned.
            let redone = timeline.is_some_and(|t| t > current_timeline)
                || last_update.is_some_and(|l| u < l);
            if redone {
                pts.retain(|&(pu, _, _): &(Option<u64>, f64, f64)| pu.is_none_or(|pu| pu < u));
            }
            last_update = Some(u);
        }
        current_timeline = current_timeline.max(timeline.unwrap_or(0));
        if let (Some(x), Some(y)) =
            (v.get("env_step").and_then(Value::as_f64), v.get(field).and_then(Value::as_f64))
        {
            pts.push((update, x, y));
        }
    }
    pts.into_iter().map(|(_, x, y)| (x, y)).collect()
}

/// The run's method and name, from its config.toml.
pub fn label(run: &std::path::Path) -> String {
    let name = run.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let method = std::fs::read_to_string(run.join("config.toml"))
        .ok()
        .and_then(|t| t.parse::<toml::Table>().ok())
        .and_then(|t| t.get("train")?.get("method")?.as_str().map(str::to_string));
    match method {
        Some(m) if m != name => format!("{m} ({name})"),
        Some(m) => m,
        None => name,
    }
}

pub use navthinker_experiment::chart::register_font;
