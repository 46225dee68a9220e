//! `navthinker scene`: export a procedural scene, or measure a family.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Subcommand;
use navthinker_env::mesh::floor::NavOptions;
use navthinker_env::render::SceneRenderer;
use navthinker_env::scene::{Family, PrismKind, ProceduralId, Scene, SceneId, Split};
use navthinker_env::{SceneAssets, Vec2, export};

use crate::scene_args::SceneArgs;
use navthinker_train::AppConfig;
use serde_json::json;

#[derive(Debug, Subcommand)]
pub enum SceneCmd {
    /// Write a scene as a Wavefront OBJ mesh and/or a ROS map_server map (.yaml + .pgm).
    Export {
        #[command(flatten)]
        scene: SceneArgs,
        #[arg(long)]
        obj: Option<PathBuf>,
        /// The map's YAML path; the PGM is written next to it.
        #[arg(long)]
        map: Option<PathBuf>,
        /// Map resolution, metres per pixel.
        #[arg(long, default_value_t = 0.05)]
        resolution: f32,
    },
    /// Import a real mesh (glTF/GLB, PLY, OBJ): convert it to the world frame,
    /// find its navigable floor, and write DIR/scene.json, mesh.ply and the
    /// floor as a ROS map (floor.yaml + floor.pgm).
    Import {
        /// The mesh file.
        #[arg(long)]
        mesh: PathBuf,
        /// The file's up axis, y or z (default: a Habitat stage config beside it, else the format's convention).
        #[arg(long)]
        up: Option<String>,
        /// The file's unit, m, cm or mm (default: mm when it is over 300 units across, else m).
        #[arg(long)]
        unit: Option<String>,
        /// The directory to create (must not exist or be empty).
        #[arg(long)]
        out: PathBuf,
        /// Floor cells, metres.
        #[arg(long, default_value_t = NavOptions::default().resolution)]
        resolution: f32,
        /// Free height needed above the floor, metres.
        #[arg(long, default_value_t = NavOptions::default().agent_height)]
        agent_height: f32,
        /// Largest step between neighbouring cells, metres.
        #[arg(long, default_value_t = NavOptions::default().max_climb)]
        max_climb: f32,
        /// Steepest walkable surface, degrees.
        #[arg(long, default_value_t = NavOptions::default().max_slope_degrees)]
        max_slope: f32,
        /// Take the level at this height (default: the lowest large level).
        #[arg(long)]
        floor_height: Option<f32>,
        #[arg(long)]
        json: bool,
    },
    /// Measure a family's distributions over many scenes (`--family`), or
    /// describe one scene (`--scene NAME`: a mesh, imported directory or ROS map).
    Stats {
        #[arg(long, required_unless_present = "scene", conflicts_with = "scene")]
        family: Option<String>,
        /// One scene by name (see `scene export --scene`).
        #[arg(long)]
        scene: Option<String>,
        #[arg(long, default_value = "train")]
        split: String,
        #[arg(long, default_value_t = 100)]
        count: u32,
        #[arg(long)]
        json: bool,
    },
}

pub fn scene(cfg: &AppConfig, c: SceneCmd) -> Result<()> {
    match c {
        SceneCmd::Export { scene, obj, map, resolution } => {
            export_scene(cfg, &scene, obj, map, resolution)
        }
        SceneCmd::Import {
            mesh,
            up,
            unit,
            out,
            resolution,
            agent_height,
            max_climb,
            max_slope,
            floor_height,
            json,
        } => {
            let nav = NavOptions {
                resolution,
                agent_height,
                max_climb,
                max_slope_degrees: max_slope,
                floor_height,
            };
            import_scene(&mesh, (up, unit), &nav, &out, json)
        }
        SceneCmd::Stats { scene: Some(name), json, .. } => {
            one_scene_stats(cfg, &name.parse()?, json)
        }
        SceneCmd::Stats { family, split, count, json, .. } => {
            let family = family.context("--family F or --scene NAME")?;
            scene_stats(cfg, family.parse()?, split.parse()?, count, json)
        }
    }
}

/// `scene export`: the scene as an OBJ mesh and/or a ROS map.
fn export_scene(
    cfg: &AppConfig,
    scene: &SceneArgs,
    obj: Option<PathBuf>,
    map: Option<PathBuf>,
    resolution: f32,
) -> Result<()> {
    if obj.is_none() && map.is_none() {
        bail!("give --obj FILE and/or --map FILE.yaml");
    }
    if !(resolution > 0.0 && resolution <= 1.0) {
        bail!("--resolution {resolution} must be in (0, 1] m");
    }
    let id = scene.id()?;
    let assets = SceneAssets::build(&id, &cfg.env)?;
    let s = &assets.scene;
    if let Some(p) = obj {
        match &assets.renderer {
            // A mesh scene's OBJ is its mesh, in the world frame.
            SceneRenderer::Mesh(m) => {
                export::write_mesh_obj(m.mesh(), &p, &format!("{id}: {}", assets.source))?
            }
            SceneRenderer::Prisms(_) => export::write_obj(s, &p)?,
        }
    }
    if let Some(p) = map {
        export::write_ros_map(s, &p, resolution)?;
    }
    Ok(())
}

/// `scene import`: `mesh` (its `(up, unit)` as given) converted into `out`
/// with its floor found by `nav`, and what was found printed.
fn import_scene(
    mesh: &std::path::Path,
    (up, unit): (Option<String>, Option<String>),
    nav: &NavOptions,
    out: &std::path::Path,
    json: bool,
) -> Result<()> {
    use navthinker_env::mesh::{MeshOptions, import::import};
    let opts = MeshOptions {
        up: up.map(|s| s.parse()).transpose()?,
        unit: unit.map(|s| s.parse()).transpose()?,
    };
    let (info, loaded, floor) = import(mesh, &opts, nav, out)?;
    if json {
        println!("{}", serde_json::to_string(&info)?);
    } else {
        println!("{}", loaded.describe());
        println!(
            "floor at {:.3} m: {:.1} m² free of {:.1} m² on its level ({} × {} cells of {} m); {} level(s) found:",
            floor.floor,
            info.free_area_m2,
            floor.levels[floor.chosen].area_m2,
            floor.grid.width,
            floor.grid.height,
            nav.resolution,
            floor.levels.len()
        );
        for (k, l) in floor.levels.iter().take(8).enumerate() {
            println!(
                "  {:.2} m, {:.1} m²{}",
                l.height,
                l.area_m2,
                if k == floor.chosen { "  (chosen)" } else { "" }
            );
        }
        println!("wrote {}/scene.json, mesh.ply, floor.yaml, floor.pgm", out.display());
    }
    Ok(())
}

fn scene_stats(
    cfg: &AppConfig,
    family: Family,
    split: Split,
    count: u32,
    as_json: bool,
) -> Result<()> {
    let mut cols: Vec<(&str, Vec<f64>)> = [
        "extent_x_m",
        "extent_y_m",
        "area_m2",
        "rooms",
        "door_width_m",
        "furniture_per_m2",
        "furniture_cover",
        "low_furniture_frac",
        "ceiling_m",
        "navigable_m2",
    ]
    .iter()
    .map(|n| (*n, Vec::new()))
    .collect();
    for i in 0..count {
        let s = Scene::generate(ProceduralId { family, split, index: i });
        let vals = scene_values(&s, cfg);
        for (c, v) in cols.iter_mut().zip(vals) {
            if !v.is_nan() {
                c.1.push(v);
            }
        }
        cols[4].1.extend(s.doors.iter().map(|&d| d as f64));
    }
    print_scene_stats(family, split, count, &cols, as_json);
    Ok(())
}

/// One generated scene's numbers in `scene stats`'s column order (NaN for
/// the door widths, which are many per scene).
fn scene_values(s: &Scene, cfg: &AppConfig) -> [f64; 10] {
    let e = s.extent();
    let area = (e.x * e.y) as f64;
    let furn: Vec<_> = s.prisms.iter().filter(|p| p.kind == PrismKind::Furniture).collect();
    let cover: f64 = furn.iter().map(|p| poly_area(&p.footprint)).sum();
    let low = furn.iter().filter(|p| p.height < cfg.env.depth.height).count() as f64
        / furn.len().max(1) as f64;
    let free = navigable_area(s, cfg);
    [
        e.x as f64,
        e.y as f64,
        area,
        s.rooms.len() as f64,
        f64::NAN,
        furn.len() as f64 / area,
        cover / area,
        low,
        s.ceiling_height as f64,
        free,
    ]
}

/// Mean, min, median and max of `v`.
fn column_stat(v: &[f64]) -> (f64, f64, f64, f64) {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let mean = s.iter().sum::<f64>() / s.len().max(1) as f64;
    (
        mean,
        s.first().copied().unwrap_or(0.0),
        s.get(s.len() / 2).copied().unwrap_or(0.0),
        s.last().copied().unwrap_or(0.0),
    )
}

/// `scene stats --family`'s columns, as JSON or a markdown table.
fn print_scene_stats(
    family: Family,
    split: Split,
    count: u32,
    cols: &[(&str, Vec<f64>)],
    as_json: bool,
) {
    if as_json {
        let m: serde_json::Map<_, _> = cols
            .iter()
            .map(|(n, v)| {
                let (mean, min, med, max) = column_stat(v);
                (n.to_string(), json!({"mean": mean, "min": min, "median": med, "max": max}))
            })
            .collect();
        println!(
            "{}",
            json!({"family": family.name(), "split": split.name(), "scenes": count, "stats": m})
        );
    } else {
        println!("{family} / {split}, {count} scenes");
        println!("| quantity | mean | min | median | max |\n|---|---|---|---|---|");
        for (n, v) in cols {
            let (mean, min, med, max) = column_stat(v);
            println!("| {n} | {mean:.2} | {min:.2} | {med:.2} | {max:.2} |");
        }
    }
}

fn poly_area(p: &[Vec2]) -> f64 {
    (0..p.len()).map(|i| p[i].perp_dot(p[(i + 1) % p.len()]) as f64).sum::<f64>().abs() * 0.5
}

fn navigable_area(s: &Scene, cfg: &AppConfig) -> f64 {
    let m = navthinker_env::grid::FreeMask::new(s, cfg.env.grid_resolution, cfg.env.robot.radius);
    let c = m.components();
    c.first().map_or(0, Vec::len) as f64 * (m.grid.resolution as f64).powi(2)
}

/// One scene's numbers: where it came from, its bounds, floor, navigable
/// area and what ORCA and the renderer get.
fn one_scene_stats(cfg: &AppConfig, id: &SceneId, as_json: bool) -> Result<()> {
    let a = SceneAssets::build(id, &cfg.env)?;
    let s = &a.scene;
    let cell = (a.robot_nav.grid.resolution as f64).powi(2);
    let robot_nav_m2 = a.robot_nav.count() as f64 * cell;
    let human_nav_m2 = a.human_nav.count() as f64 * cell;
    let comps = a.robot_free.components().len();
    let (renderer, triangles) = match &a.renderer {
        SceneRenderer::Mesh(m) => ("mesh ray caster", m.mesh().triangles.len()),
        SceneRenderer::Prisms(_) => ("prisms", 0),
    };
    let e = s.extent();
    if as_json {
        println!(
            "{}",
            json!({
                "scene": id.to_string(), "source": a.source, "min": [s.min.x, s.min.y], "max": [s.max.x, s.max.y],
                "floor_height_m": a.floor_height, "ceiling_m": s.ceiling_height, "obstacle_boxes": s.prisms.len(),
                "orca_obstacle_edges": a.obstacles.edge_count(), "robot_navigable_m2": robot_nav_m2, "human_navigable_m2": human_nav_m2,
                "robot_free_components": comps, "renderer": renderer, "triangles": triangles,
            })
        );
    } else {
        println!("{id}: {}", a.source);
        println!("| quantity | value |\n|---|---|");
        println!(
            "| bounds (m) | ({:.2}, {:.2}) – ({:.2}, {:.2}), {:.2} × {:.2} |",
            s.min.x, s.min.y, s.max.x, s.max.y, e.x, e.y
        );
        println!("| floor height (m) | {:.3} |", a.floor_height);
        println!("| height above the floor (m) | {:.2} |", s.ceiling_height);
        println!("| robot navigable area, largest component (m²) | {robot_nav_m2:.2} |");
        println!("| robot free components | {comps} |");
        println!("| human navigable area (m²) | {human_nav_m2:.2} |");
        println!("| obstacle boxes (collision, free space) | {} |", s.prisms.len());
        println!("| ORCA obstacle edges | {} |", a.obstacles.edge_count());
        println!(
            "| renderer | {renderer}{} |",
            if triangles > 0 { format!(", {triangles} triangles") } else { String::new() }
        );
    }
    Ok(())
}
