//! Episode files: determinism, round trips, and hostile input.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the test failing

use std::path::Path;

use navthinker_env::episode::{DefaultSet, GenerateConfig, generate};
use navthinker_env::geodesic::DistanceField;
use navthinker_env::scene::{Family, Split};
use navthinker_env::{AssetCache, Dataset, EnvConfig};
use proptest::prelude::*;

/// A scratch file path in a per-test directory that is removed when the test ends.
struct Scratch(std::path::PathBuf);

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

impl Scratch {
    fn new(test: &str) -> Scratch {
        let d = std::env::temp_dir().join(format!("navthinker-ep-{}-{test}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        Scratch(d)
    }
    fn file(&self, name: &str) -> std::path::PathBuf {
        self.0.join(name)
    }
}

#[test]
fn generation_is_bit_identical_and_round_trips() {
    let assets = AssetCache::new(EnvConfig::default());
    let cfg = GenerateConfig::default();
    let a = generate(&assets, Family::Mp3dLike, Split::Val, 20, 3, 17, &cfg).unwrap();
    let b = generate(
        &AssetCache::new(EnvConfig::default()),
        Family::Mp3dLike,
        Split::Val,
        20,
        3,
        17,
        &cfg,
    )
    .unwrap();
    assert_eq!(a.to_json(), b.to_json());
    let c = generate(&assets, Family::Mp3dLike, Split::Val, 20, 3, 18, &cfg).unwrap();
    assert_ne!(a.to_json(), c.to_json());
    let dir = Scratch::new("roundtrip");
    let p = dir.file("a.json.gz");
    a.write(&p).unwrap();
    let back = Dataset::read(&p).unwrap();
    // Positions and distances come back bit-exact; yaws through the quaternion to float rounding.
    assert_eq!(back.episodes.len(), a.episodes.len());
    for (x, y) in back.episodes.iter().zip(&a.episodes) {
        assert_eq!((&x.episode_id, &x.scene, &x.humans), (&y.episode_id, &y.scene, &y.humans));
        for (r, s) in x.robots.iter().zip(&y.robots) {
            assert_eq!((r.start, r.goal, r.geodesic), (s.start, s.goal, s.geodesic));
            assert!(
                navthinker_env::episode::wrap_angle(r.yaw - s.yaw).abs() < 1e-6,
                "{} vs {}",
                r.yaw,
                s.yaw
            );
        }
    }
    assert_eq!(std::fs::read(&p).unwrap(), {
        a.write(&dir.file("b.json.gz")).unwrap();
        std::fs::read(dir.file("b.json.gz")).unwrap()
    });
}

#[test]
fn episodes_respect_the_distance_range_and_geodesic_is_at_least_euclidean() {
    let assets = AssetCache::new(EnvConfig::default());
    let cfg = GenerateConfig { min_geodesic: 2.0, max_geodesic: 9.0, ..Default::default() };
    let d = generate(&assets, Family::Hm3dLike, Split::Train, 40, 2, 3, &cfg).unwrap();
    let mut trivial = 0;
    for e in &d.episodes {
        let a = assets.get(&e.scene).unwrap();
        assert!(e.humans.len() <= 6);
        for r in &e.robots {
            assert!(r.geodesic >= 2.0 && r.geodesic <= 9.0, "{}", r.geodesic);
            let euc = (r.goal - r.start).length();
            assert!(r.geodesic >= euc - 1e-3, "geodesic {} < euclidean {euc}", r.geodesic);
            trivial += (r.geodesic / euc < 1.1) as u32;
            assert!(a.robot_nav.is_navigable(r.start) && a.robot_nav.is_navigable(r.goal));
            // The stored geodesic is the field's value both ways round (symmetry of the metric).
            let back = DistanceField::new(&a.robot_nav, r.goal).distance(r.start);
            assert!(
                (back - r.geodesic).abs() < 0.02 * r.geodesic + 0.05,
                "{back} vs {}",
                r.geodesic
            );
        }
    }
    // Habitat's rule keeps only ~2 % of near-straight pairs.
    assert!(trivial <= 8, "{trivial} trivial pairs of 80");
}

#[test]
fn the_default_sets_exist_with_their_sizes() {
    let assets = AssetCache::new(EnvConfig::default());
    let s = DefaultSet::find("mp3d-like/val").unwrap();
    assert_eq!((s.count, s.robots, s.family, s.split), (300, 1, Family::Mp3dLike, Split::Val));
    let m = DefaultSet { count: 5, ..DefaultSet::find("hm3d-like/val-multi").unwrap() };
    let d = m.generate(&assets, &GenerateConfig::default()).unwrap();
    assert!(d.episodes.iter().all(
        |e| e.robots.len() == 3 && e.scene.procedural().is_some_and(|p| p.split == Split::Val)
    ));
    assert!(DefaultSet::find("gibson/val").is_err());
}

#[test]
fn truncated_and_corrupt_files_are_clear_errors() {
    let assets = AssetCache::new(EnvConfig::default());
    let d = generate(&assets, Family::Hm3dLike, Split::Val, 3, 1, 1, &GenerateConfig::default())
        .unwrap();
    let dir = Scratch::new("corrupt");
    let p = dir.file("t.json.gz");
    d.write(&p).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    let cut = dir.file("cut.json.gz");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = Dataset::read(&cut).unwrap_err().to_string();
    assert!(e.contains("cut.json.gz") && e.contains("gzip"), "{e}");
    let e = Dataset::read(Path::new("/nonexistent/x.json.gz")).unwrap_err().to_string();
    assert!(e.contains("x.json.gz"), "{e}");
    let json = d.to_json();
    let e = Dataset::from_json(&json.as_bytes()[..json.len() - 10], Path::new("half.json"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("half.json"), "{e}");
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 400, .. ProptestConfig::default() })]

    /// Any byte string: an error or a dataset, never a panic.
    #[test]
    fn reader_never_panics_on_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
        let _ = Dataset::from_json(&bytes, Path::new("fuzz.json"));
    }

    /// Valid files with one character changed or a suffix cut off.
    #[test]
    fn reader_never_panics_on_mutations(pos in 0usize..2000, byte in any::<u8>(), cut in 0usize..2000) {
        let json = r#"{"episodes":[{"episode_id":"0","scene_id":"hm3d-like/val/0","start_position":[1.5,0.0,-2.0],"start_rotation":[0.0,0.3826834,0.0,0.9238795],"goals":[{"position":[4.0,0.0,-3.5]}],"info":{"geodesic_distance":3.2},"humans":[{"route":[[2.0,0.0,-1.0],[5.0,0.0,-4.0]],"speed_scale":1.1}],"robots":[{"start_position":[3.0,0.0,-2.0],"start_rotation":[0.0,0.0,0.0,1.0],"goals":[{"position":[1.0,0.0,-1.0]}],"info":{"geodesic_distance":2.3}}]}]}"#;
        let mut b = json.as_bytes().to_vec();
        let i = pos % b.len();
        b[i] = byte;
        b.truncate(b.len() - cut % b.len());
        match Dataset::from_json(&b, Path::new("mut.json")) {
            Ok(d) => prop_assert!(d.episodes.len() <= 1),
            Err(e) => prop_assert!(e.to_string().contains("mut.json")),
        }
        // The unmutated file parses, with the frames converted.
        let d = Dataset::from_json(json.as_bytes(), Path::new("ok.json")).unwrap();
        prop_assert_eq!(d.episodes[0].robots.len(), 2);
        prop_assert!((d.episodes[0].robots[0].start.y - 2.0).abs() < 1e-6);
    }
}

#[test]
fn oversized_or_special_files_are_refused_before_they_are_read_whole() {
    let dir = std::env::temp_dir().join(format!("navthinker-episodes-big-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // 3 MiB of zeros compress to a few KiB: the limit applies to what they decompress to.
    let p = dir.join("bomb.json.gz");
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
    std::io::Write::write_all(&mut gz, &vec![b' '; 3 << 20]).unwrap();
    std::fs::write(&p, gz.finish().unwrap()).unwrap();
    assert!(std::fs::metadata(&p).unwrap().len() < 1 << 20);
    let e = Dataset::read_limited(&p, 2 << 20).unwrap_err().to_string();
    assert!(e.contains("bomb.json.gz") && e.contains("2 MiB"), "{e}");
    let e = Dataset::read_limited(Path::new("/dev/zero"), 2 << 20).unwrap_err().to_string();
    assert!(e.contains("not a regular file"), "{e}");
    let e = Dataset::read(&dir).unwrap_err().to_string();
    assert!(e.contains("not a regular file"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn human_counts_follow_the_scene_area_and_share_the_agent_slots() {
    let assets = AssetCache::new(EnvConfig::default());
    let cfg = GenerateConfig { scenes: 6, ..Default::default() };
    let mean = |family: Family, robots: usize| {
        let d = generate(&assets, family, Split::Val, 60, robots, 17, &cfg).unwrap();
        d.episodes.iter().map(|e| e.humans.len()).sum::<usize>() as f64 / d.episodes.len() as f64
    };
    let (small, large) = (mean(Family::Hm3dLike, 1), mean(Family::Mp3dLike, 1));
    eprintln!("mean humans: hm3d-like {small:.2}, mp3d-like {large:.2}");
    // Apartments of ~50 m² walkable floor get one or two; buildings of ~180 m² the cap.
    assert!(small > 0.8 && small < 2.5, "{small}");
    assert!(large > 4.5 && large <= 6.0, "{large}");
    // Three robots leave four of Falcon's seven agent slots to humans.
    let d = generate(&assets, Family::Mp3dLike, Split::Val, 30, 3, 17, &cfg).unwrap();
    assert!(d.episodes.iter().all(|e| e.humans.len() <= 4));
    assert!(d.episodes.iter().any(|e| e.humans.len() == 4));
    // human_area = 0: uniform in the range whatever the area.
    let u = GenerateConfig { human_area: 0.0, humans: [2, 2], ..cfg.clone() };
    let d = generate(&assets, Family::Mp3dLike, Split::Val, 10, 1, 17, &u).unwrap();
    assert!(d.episodes.iter().all(|e| e.humans.len() == 2));
}

/// A worker's shard: the episodes of some scenes, drawn alone, are those
/// of the whole set (ids, streams, order), and the set's per-scene counts
/// are known without drawing.
#[test]
fn a_shard_draws_the_same_episodes_as_the_whole_set() {
    let assets = AssetCache::new(EnvConfig::default());
    let set = DefaultSet { count: 23, ..DefaultSet::find("hm3d-like/val").unwrap() };
    let cfg = GenerateConfig::default();
    let whole = set.generate(&assets, &cfg).unwrap();
    let mine = |id: &navthinker_env::scene::SceneId| {
        id.to_string().ends_with("/1") || id.to_string().ends_with("/7")
    };
    let shard = set.generate_where(&assets, &cfg, &mine).unwrap();
    let want: Vec<_> = whole.episodes.iter().filter(|e| mine(&e.scene)).cloned().collect();
    assert_eq!(shard.episodes.len(), 5, "scenes 1 and 7 of 10 hold 3 + 2 of 23");
    assert_eq!(shard.episodes, want);
    let counts = set.scene_counts();
    assert_eq!(counts.iter().map(|(_, n)| n).sum::<usize>(), 23);
    for (id, n) in counts {
        assert_eq!(whole.episodes.iter().filter(|e| e.scene == id).count(), n, "{id}");
    }
}
