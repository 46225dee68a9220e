//! `navthinker report`: one self-contained HTML page of runs (curves as
//! inline SVG, images as inline PNG, no network fetch), and `/train/stats`
//! as CSV or JSON Lines for plotting elsewhere.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Result, bail};
use base64::Engine as _;
use clap::Args;
use navthinker_runfiles::topics;
use serde_json::Value;

use crate::curves::{label, messages, series_of};

#[derive(Debug, Args)]
pub struct ReportArgs {
    /// Run directories (each has a metrics.mcap), comma separated.
    #[arg(long, value_delimiter = ',', required = true)]
    runs: Vec<PathBuf>,
    /// The HTML page to write.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Also `/train/stats` of every run as CSV (one row per update, a `run` column first).
    #[arg(long)]
    csv: Option<PathBuf>,
    /// Also `/train/stats` of every run as JSON Lines (each message with a `run` field).
    #[arg(long)]
    jsonl: Option<PathBuf>,
}

const TOPICS: [&str; 6] = [
    topics::TRAIN_STATS,
    topics::EVAL_VAL,
    topics::WORLD_MODEL_EVAL,
    topics::IMAGES_DEPTH,
    topics::IMAGES_PREDICTED_DEPTH,
    topics::WORLD_MODEL_IMAGINED,
];

/// The curves: (title, topic, field).
const CURVES: [(&str, &str, &str); 14] = [
    ("Held-out SR", "/eval/val", "sr"),
    ("Held-out SPL", "/eval/val", "spl"),
    ("Held-out PSC", "/eval/val", "psc"),
    ("Held-out H-Coll", "/eval/val", "h_coll"),
    ("Training SR (recent episodes)", "/train/stats", "charts/recent_sr"),
    ("Robot-steps per second", "/train/stats", "charts/sps"),
    ("Policy loss", "/train/stats", "losses/policy"),
    ("Value loss", "/train/stats", "losses/value"),
    ("Entropy", "/train/stats", "losses/entropy"),
    ("Approx. KL", "/train/stats", "losses/approx_kl"),
    ("World model: latent loss", "/train/stats", "worldmodel/latent"),
    ("World model: depth L1", "/train/stats", "worldmodel/depth_l1"),
    ("World model (held out): depth RMSE", "/worldmodel/eval", "depth_rmse"),
    ("World model (held out): cosine similarity", "/worldmodel/eval", "cos_sim"),
];

const COLORS: [&str; 8] =
    ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf"];

struct Run {
    dir: PathBuf,
    label: String,
    config: Option<String>,
    hash: Option<String>,
    topics: BTreeMap<String, Vec<Value>>,
}

fn load(dir: &Path) -> Result<Run> {
    if !dir.join("metrics.mcap").is_file() {
        bail!("{}: not a run directory (no metrics.mcap)", dir.display());
    }
    let topics = messages(dir, &TOPICS)?;
    let config = std::fs::read_to_string(dir.join("config.toml")).ok();
    let hash = match &config {
        Some(text) => Some(
            match navthinker_train::AppConfig::from_toml(
                text,
                &dir.join("config.toml").display().to_string(),
            ) {
                Ok(cfg) => navthinker_experiment::config_hash(&cfg)?,
                Err(_) => navthinker_runfiles::config_hash(text),
            },
        ),
        None => None,
    };
    Ok(Run { dir: dir.to_path_buf(), label: label(dir), config, hash, topics })
}

pub fn report(a: ReportArgs) -> Result<()> {
    if a.out.is_none() && a.csv.is_none() && a.jsonl.is_none() {
        bail!("give --out FILE.html, --csv FILE or --jsonl FILE");
    }
    let runs: Vec<Run> = a.runs.iter().map(|d| load(d)).collect::<Result<_>>()?;
    if let Some(p) = &a.out {
        navthinker_runfiles::write_atomic(p, page(&runs).as_bytes())?;
        println!(
            "wrote {} ({} run{})",
            p.display(),
            runs.len(),
            if runs.len() == 1 { "" } else { "s" }
        );
    }
    if let Some(p) = &a.csv {
        navthinker_runfiles::write_atomic(p, csv(&runs).as_bytes())?;
        println!("wrote {}", p.display());
    }
    if let Some(p) = &a.jsonl {
        let mut s = String::new();
        for r in &runs {
            for m in r.topics.get("/train/stats").into_iter().flatten() {
                let mut m = m.clone();
                if let Some(o) = m.as_object_mut() {
                    o.insert("run".into(), Value::String(r.label.clone()));
                }
                s.push_str(&serde_json::to_string(&m)?);
                s.push('\n');
            }
        }
        navthinker_runfiles::write_atomic(p, s.as_bytes())?;
        println!("wrote {}", p.display());
    }
    Ok(())
}

/// Every scalar field of `/train/stats` (arrays and objects left out), one row per message.
fn csv(runs: &[Run]) -> String {
    let mut cols = BTreeSet::new();
    for r in runs {
        for m in r.topics.get("/train/stats").into_iter().flatten() {
            if let Some(o) = m.as_object() {
                cols.extend(
                    o.iter()
                        .filter(|(_, v)| !v.is_array() && !v.is_object())
                        .map(|(k, _)| k.clone()),
                );
            }
        }
    }
    let cols: Vec<String> = cols.into_iter().collect();
    let quote = |s: &str| {
        if s.contains([',', '"', '\n']) {
            format!("\"{}\"", s.replace('"', "\"\""))
        } else {
            s.to_string()
        }
    };
    let mut s = std::iter::once("run".to_string())
        .chain(cols.iter().map(|c| quote(c)))
        .collect::<Vec<_>>()
        .join(",");
    s.push('\n');
    for r in runs {
        for m in r.topics.get("/train/stats").into_iter().flatten() {
            let cells = cols.iter().map(|c| match m.get(c) {
                None | Some(Value::Null) => String::new(),
                Some(Value::String(t)) => quote(t),
                Some(v) => v.to_string(),
            });
            s.push_str(
                &std::iter::once(quote(&r.label)).chain(cells).collect::<Vec<_>>().join(","),
            );
            s.push('\n');
        }
    }
    s
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

fn num(v: f64) -> String {
    if v == 0.0 {
        "0".into()
    } else if v.abs() >= 1e4 || v.abs() < 1e-3 {
        format!("{v:.3e}")
    } else {
        format!("{v:.4}").trim_end_matches('0').trim_end_matches('.').to_string()
    }
}

/// Round tick positions covering `[lo, hi]`: steps of 1, 2 or 5 × 10^k, about four of them.
fn ticks(lo: f64, hi: f64) -> Vec<f64> {
    let raw = (hi - lo) / 4.0;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let mut t = (lo / step).ceil() * step;
    let mut out = Vec::new();
    while t <= hi + step * 1e-9 && out.len() < 12 {
        out.push(if t.abs() < step * 1e-9 { 0.0 } else { t });
        t += step;
    }
    out
}

/// Robot-step counts as 250k, 1.5M.
fn steps_label(x: f64) -> String {
    if x.abs() >= 1e6 {
        format!("{}M", num(x / 1e6))
    } else if x.abs() >= 1e3 {
        format!("{}k", num(x / 1e3))
    } else {
        num(x)
    }
}

/// A line chart of every run's points, as inline SVG.
fn chart(title: &str, series: &[(usize, Vec<(f64, f64)>)]) -> String {
    let (w, h, l, r, t, b) = (420.0, 240.0, 56.0, 22.0, 28.0, 36.0);
    let pts = series.iter().flat_map(|(_, p)| p.iter());
    let (mut x0, mut x1, mut y0, mut y1) =
        (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for &(x, y) in pts {
        (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
    }
    let mut s = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" class=\"chart\" viewBox=\"0 0 {w} {h}\" width=\"{w}\" height=\"{h}\" role=\"img\" aria-label=\"{}\">",
        esc(title)
    );
    let _ = write!(s, "<text x=\"{}\" y=\"18\" class=\"title\">{}</text>", w / 2.0, esc(title));
    if !x0.is_finite() {
        let _ = write!(
            s,
            "<text x=\"{}\" y=\"{}\" class=\"empty\">no data</text></svg>",
            w / 2.0,
            h / 2.0
        );
        return s;
    }
    x0 = x0.min(0.0);
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    if y1 <= y0 {
        (y0, y1) = (y0 - 0.5, y1 + 0.5);
    }
    let pad = (y1 - y0) * 0.05;
    let (y0, y1) = (y0 - pad, y1 + pad);
    let f = Frame { w, h, l, r, t, b, x0, x1, y0, y1 };
    push_axes(&mut s, &f);
    push_lines(&mut s, &f, series);
    s.push_str("</svg>");
    s
}

/// A chart's size, margins (left, right, top, bottom) and the data range it shows.
#[derive(Debug, Clone, Copy)]
struct Frame {
    w: f64,
    h: f64,
    l: f64,
    r: f64,
    t: f64,
    b: f64,
    x0: f64,
    x1: f64,
    y0: f64,
    y1: f64,
}

impl Frame {
    /// Where data `x` is drawn.
    fn px(&self, x: f64) -> f64 {
        self.l + (x - self.x0) / (self.x1 - self.x0) * (self.w - self.l - self.r)
    }

    /// Where data `y` is drawn.
    fn py(&self, y: f64) -> f64 {
        self.h - self.b - (y - self.y0) / (self.y1 - self.y0) * (self.h - self.t - self.b)
    }
}

/// A chart's frame, grid, ticks and x label.
fn push_axes(s: &mut String, f: &Frame) {
    let Frame { w, h, l, r, t, b, x0, x1, y0, y1 } = *f;
    let _ = write!(
        s,
        "<rect x=\"{l}\" y=\"{t}\" width=\"{}\" height=\"{}\" class=\"frame\"/>",
        w - l - r,
        h - t - b
    );
    for fy in ticks(y0, y1) {
        let _ = write!(
            s,
            "<line x1=\"{l}\" x2=\"{}\" y1=\"{y:.1}\" y2=\"{y:.1}\" class=\"grid\"/><text x=\"{}\" y=\"{:.1}\" class=\"ytick\">{}</text>",
            w - r,
            l - 4.0,
            f.py(fy) + 4.0,
            num(fy),
            y = f.py(fy)
        );
    }
    for fx in ticks(x0, x1) {
        let _ = write!(
            s,
            "<text x=\"{:.1}\" y=\"{}\" class=\"xtick\">{}</text>",
            f.px(fx),
            h - b + 14.0,
            steps_label(fx)
        );
    }
    let _ = write!(
        s,
        "<text x=\"{}\" y=\"{}\" class=\"xlabel\">robot-steps</text>",
        (l + w - r) / 2.0,
        h - 4.0
    );
}

/// Every run's points as a line (and dots, when there are few).
fn push_lines(s: &mut String, f: &Frame, series: &[(usize, Vec<(f64, f64)>)]) {
    for (i, p) in series {
        let c = COLORS[i % COLORS.len()];
        let coords: Vec<String> =
            p.iter().map(|&(x, y)| format!("{:.1},{:.1}", f.px(x), f.py(y))).collect();
        let _ = write!(
            s,
            "<polyline fill=\"none\" stroke=\"{c}\" stroke-width=\"1.6\" points=\"{}\"/>",
            coords.join(" ")
        );
        if p.len() <= 40 {
            for &(x, y) in p {
                let _ = write!(
                    s,
                    "<circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"2.2\" fill=\"{c}\"/>",
                    f.px(x),
                    f.py(y)
                );
            }
        }
    }
}

/// The newest image of `topic` (a `foxglove.RawImage` in JSON, 32FC1) as an inline PNG, scaled ×`zoom`.
fn image(msgs: Option<&Vec<Value>>, zoom: u32) -> Option<(String, Value)> {
    use image::ImageEncoder;
    let m = msgs?.last()?;
    let (w, h) = (m.get("width")?.as_u64()? as usize, m.get("height")?.as_u64()? as usize);
    if m.get("encoding")?.as_str()? != "32FC1" || w == 0 || h == 0 {
        return None;
    }
    let raw = base64::engine::general_purpose::STANDARD.decode(m.get("data")?.as_str()?).ok()?;
    if raw.len() != w * h * 4 {
        return None;
    }
    let v: Vec<f32> =
        raw.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    let hi = v.iter().copied().filter(|x| x.is_finite()).fold(0.0f32, f32::max).max(1e-6);
    let z = zoom.max(1) as usize;
    let (zw, zh) = (w * z, h * z);
    let mut px = Vec::with_capacity(zw * zh);
    for y in 0..zh {
        for x in 0..zw {
            let d = v[(y / z) * w + x / z];
            px.push(if d.is_finite() {
                (255.0 * (1.0 - (d / hi).clamp(0.0, 1.0))) as u8
            } else {
                0
            });
        }
    }
    let mut png = Vec::new();
    image::codecs::png::PngEncoder::new(&mut png)
        .write_image(&px, zw as u32, zh as u32, image::ExtendedColorType::L8)
        .ok()?;
    let meta = serde_json::json!({"update": m.get("update"), "env_step": m.get("env_step"), "width": w, "height": h});
    Some((base64::engine::general_purpose::STANDARD.encode(png), meta))
}

fn page(runs: &[Run]) -> String {
    let mut s = String::new();
    push_head(&mut s, runs);
    push_runs_table(&mut s, runs);
    push_curves(&mut s, runs);
    push_evals(&mut s, runs);
    push_world_model(&mut s, runs);
    push_configs(&mut s, runs);
    s.push_str("</body></html>\n");
    s
}

/// The page's head and style, and its title.
fn push_head(s: &mut String, runs: &[Run]) {
    s.push_str("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>NavThinker-RS report</title><style>\n");
    s.push_str("body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;margin:24px;color:#222;max-width:1400px}h1{font-size:22px}h2{font-size:18px;margin-top:28px;border-bottom:1px solid #ddd}\n");
    s.push_str("table{border-collapse:collapse;font-size:13px}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}th{background:#f4f4f4}td.l,th.l{text-align:left}\n");
    s.push_str(".charts{display:flex;flex-wrap:wrap;gap:8px}.chart{border:1px solid #eee;background:#fff}.chart .title{font-size:13px;text-anchor:middle;font-weight:600}\n");
    s.push_str(".chart .frame{fill:none;stroke:#999}.chart .grid{stroke:#eee}.chart .ytick{font-size:10px;text-anchor:end}.chart .xtick{font-size:10px;text-anchor:middle}.chart .xlabel{font-size:10px;text-anchor:middle;fill:#666}.chart .empty{font-size:12px;fill:#999;text-anchor:middle}\n");
    s.push_str(".swatch{display:inline-block;width:14px;height:4px;margin-right:6px;vertical-align:middle}.imgs{display:flex;gap:16px;flex-wrap:wrap}figure{margin:0}figcaption{font-size:12px;color:#555}img{image-rendering:pixelated;border:1px solid #ccc}\n");
    s.push_str("details pre{font-size:11px;background:#f8f8f8;padding:8px;max-height:400px;overflow:auto}\n</style></head><body>\n");
    let _ = writeln!(
        s,
        "<h1>NavThinker-RS report: {} run{}</h1>",
        runs.len(),
        if runs.len() == 1 { "" } else { "s" }
    );
}

/// The table of runs: colour, directory, config hash, last update and robot-steps.
fn push_runs_table(s: &mut String, runs: &[Run]) {
    s.push_str("<table><tr><th class=\"l\">run</th><th class=\"l\">directory</th><th class=\"l\">config hash</th><th>updates</th><th>robot-steps</th></tr>\n");
    for (i, r) in runs.iter().enumerate() {
        let stats = r.topics.get("/train/stats");
        let last = stats.and_then(|v| v.last());
        let _ = writeln!(
            s,
            "<tr><td class=\"l\"><span class=\"swatch\" style=\"background:{}\"></span>{}</td><td class=\"l\">{}</td><td class=\"l\"><code>{}</code></td><td>{}</td><td>{}</td></tr>",
            COLORS[i % COLORS.len()],
            esc(&r.label),
            esc(&r.dir.display().to_string()),
            esc(r.hash.as_deref().unwrap_or("(no config.toml)")),
            last.and_then(|m| m.get("update")).map_or("-".into(), |v| v.to_string()),
            last.and_then(|m| m.get("env_step")).map_or("-".into(), |v| v.to_string()),
        );
    }
    s.push_str("</table>\n");
}

/// The learning curves, one chart each of [`CURVES`].
fn push_curves(s: &mut String, runs: &[Run]) {
    s.push_str("<h2>Learning curves</h2><div class=\"charts\">\n");
    for (title, topic, field) in CURVES {
        let series: Vec<(usize, Vec<(f64, f64)>)> = runs
            .iter()
            .enumerate()
            .map(|(i, r)| (i, r.topics.get(topic).map(|m| series_of(m, field)).unwrap_or_default()))
            .collect();
        s.push_str(&chart(title, &series));
        s.push('\n');
    }
    s.push_str("</div>\n");
}

/// The held-out evaluations: each run's last and best SR.
fn push_evals(s: &mut String, runs: &[Run]) {
    s.push_str("<h2>Held-out evaluations</h2>\n");
    s.push_str("<table><tr><th class=\"l\">run</th><th>update</th><th>robot-steps</th><th>episodes</th><th>SR</th><th>SPL</th><th>PSC</th><th>H-Coll</th><th>T-SR</th><th>T-SPL</th></tr>\n");
    for r in runs {
        let evals = r.topics.get("/eval/val").map(Vec::as_slice).unwrap_or_default();
        let best = evals.iter().max_by(|a, b| {
            a["sr"].as_f64().unwrap_or(0.0).total_cmp(&b["sr"].as_f64().unwrap_or(0.0))
        });
        for (tag, m) in [("last", evals.last()), ("best SR", best)] {
            let Some(m) = m else { continue };
            let pct = |k: &str| {
                m.get(k).and_then(Value::as_f64).map_or("-".into(), |v| format!("{:.1}", 100.0 * v))
            };
            let _ = writeln!(
                s,
                "<tr><td class=\"l\">{} ({tag})</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
                esc(&r.label),
                m["update"],
                m["env_step"],
                m["episodes"],
                pct("sr"),
                pct("spl"),
                pct("psc"),
                pct("h_coll"),
                pct("t_sr"),
                pct("t_spl")
            );
        }
        if evals.is_empty() {
            let _ = writeln!(
                s,
                "<tr><td class=\"l\">{}</td><td colspan=\"9\" class=\"l\">no held-out evaluation logged</td></tr>",
                esc(&r.label)
            );
        }
    }
    s.push_str("</table><p>Percent; SR, SPL, PSC higher is better, H-Coll lower is better.</p>\n");
}

/// Each run's last world-model evaluation and its newest images.
fn push_world_model(s: &mut String, runs: &[Run]) {
    s.push_str("<h2>World model</h2>\n");
    for r in runs {
        let wm = r.topics.get("/worldmodel/eval").map(Vec::as_slice).unwrap_or_default();
        let Some(last) = wm.iter().rev().find(|m| m.get("held_out").is_some()).or(wm.last()) else {
            continue;
        };
        let _ = write!(s, "<h3>{}</h3><table><tr>", esc(&r.label));
        let fields: Vec<(&String, f64)> = last
            .as_object()
            .map(|o| o.iter().filter_map(|(k, v)| v.as_f64().map(|x| (k, x))).collect())
            .unwrap_or_default();
        for (k, _) in &fields {
            let _ = write!(s, "<th>{}</th>", esc(k));
        }
        s.push_str("</tr><tr>");
        for (_, v) in &fields {
            let _ = write!(s, "<td>{}</td>", num(*v));
        }
        s.push_str("</tr></table>\n<div class=\"imgs\">");
        for (topic, caption, zoom) in [
            ("/images/depth", "depth (input)", 3),
            ("/images/predicted_depth", "predicted depth (decoder)", 3),
            ("/worldmodel/imagined", "imagined lookahead", 2),
        ] {
            if let Some((png, meta)) = image(r.topics.get(topic), zoom) {
                let _ = write!(
                    s,
                    "<figure><img alt=\"{caption}\" src=\"data:image/png;base64,{png}\"><figcaption>{caption}, update {} ({}×{}; near is bright)</figcaption></figure>",
                    meta["update"], meta["width"], meta["height"]
                );
            }
        }
        s.push_str("</div>\n");
    }
}

/// Each run's configuration, folded.
fn push_configs(s: &mut String, runs: &[Run]) {
    s.push_str("<h2>Configurations</h2>\n");
    for r in runs {
        match &r.config {
            Some(c) => {
                let _ = writeln!(
                    s,
                    "<details><summary>{} — <code>{}</code></summary><pre>{}</pre></details>",
                    esc(&r.label),
                    esc(r.hash.as_deref().unwrap_or("")),
                    esc(c)
                );
            }
            None => {
                let _ = writeln!(s, "<p>{}: no config.toml</p>", esc(&r.label));
            }
        }
    }
}
