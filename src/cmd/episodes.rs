//! `navthinker episodes generate`: episode datasets.

use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::Subcommand;
use navthinker_env::AssetCache;
use navthinker_env::episode::{DefaultSet, generate};
use navthinker_train::AppConfig;

#[derive(Debug, Subcommand)]
pub enum EpisodesCmd {
    /// Generate a dataset (Habitat PointNav layout + humans + robots) to a .json.gz file.
    Generate {
        #[arg(long)]
        family: Option<String>,
        #[arg(long)]
        split: Option<String>,
        #[arg(long)]
        count: Option<usize>,
        #[arg(long, default_value_t = 1)]
        robots: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Generate a default set by name instead (e.g. hm3d-like/val).
        #[arg(long, conflicts_with_all = ["family", "split", "count"])]
        default: Option<String>,
        #[arg(long)]
        out: PathBuf,
    },
}

pub fn episodes(cfg: &AppConfig, c: EpisodesCmd) -> Result<()> {
    let EpisodesCmd::Generate { family, split, count, robots, seed, default, out } = c;
    let assets = AssetCache::new(cfg.env.clone());
    let data = if let Some(name) = default {
        DefaultSet::find(&name)?.generate(&assets, &cfg.episodes)?
    } else {
        let (Some(f), Some(s), Some(n)) = (family, split, count) else {
            bail!("give --family, --split and --count (or --default NAME)");
        };
        generate(&assets, f.parse()?, s.parse()?, n, robots, seed, &cfg.episodes)?
    };
    data.write(&out)?;
    eprintln!("wrote {} episodes to {}", data.episodes.len(), out.display());
    Ok(())
}

