//! Criterion benchmarks of the ORCA port: steps of RVO2's Circle scenario
//! (250 agents) and of the simulator's typical load (6 agents in a room with
//! a few obstacles).

use std::hint::black_box;
use std::sync::Arc;

use criterion::{BatchSize, Criterion, Throughput, criterion_group, criterion_main};
use navthinker_env::Vec2;
use navthinker_env::orca::{AgentParams, CIRCLE_PARAMS, CIRCLE_TIME_STEP, Crowd, Obstacles};

/// RVO2's Circle start: `n` agents on a circle of radius 200, goals at the antipodes.
fn circle_crowd(n: usize) -> (Crowd, Vec<Vec2>) {
    let mut crowd = Crowd::new(Arc::new(Obstacles::new(&[])));
    let mut goals = Vec::with_capacity(n);
    for i in 0..n {
        let angle = i as f64 * std::f64::consts::TAU / n as f64;
        let p = 200.0 * Vec2::new(angle.cos() as f32, angle.sin() as f32);
        crowd.add_agent(p, Vec2::ZERO, CIRCLE_PARAMS);
        goals.push(-p);
    }
    (crowd, goals)
}

fn set_prefs(crowd: &mut Crowd, goals: &[Vec2]) {
    for (i, &g) in goals.iter().enumerate() {
        let mut v = g - crowd.position(i);
        if v.length_squared() > 1.0 {
            v = v.normalize();
        }
        crowd.set_pref_velocity(i, v);
    }
}

/// Advances a Circle crowd to its dense phase (agents meeting in the centre).
fn circle_crowd_at(n: usize, steps: usize) -> (Crowd, Vec<Vec2>) {
    let (mut crowd, goals) = circle_crowd(n);
    for _ in 0..steps {
        set_prefs(&mut crowd, &goals);
        crowd.step(CIRCLE_TIME_STEP);
    }
    (crowd, goals)
}

fn bench_circle(c: &mut Criterion) {
    const STEPS: usize = 20;
    let mut group = c.benchmark_group("orca_circle_250");
    group.throughput(Throughput::Elements((250 * STEPS) as u64));
    // Sparse phase (start) and dense phase (after 800 steps, the jam in the centre).
    for (name, warm) in [("start", 0_usize), ("dense", 800)] {
        let start = circle_crowd_at(250, warm);
        group.bench_function(format!("{STEPS}_steps_{name}"), |b| {
            b.iter_batched_ref(
                || (clone_crowd(&start.0), start.1.clone()),
                |(crowd, goals)| {
                    for _ in 0..STEPS {
                        set_prefs(crowd, goals);
                        crowd.step(CIRCLE_TIME_STEP);
                    }
                    black_box(crowd.position(0))
                },
                BatchSize::SmallInput,
            )
        });
    }
    group.finish();
}

/// Crowds do not implement Clone (they share obstacles); rebuild one with the
/// same agents.
fn clone_crowd(src: &Crowd) -> Crowd {
    let mut crowd = Crowd::new(src.obstacles().clone());
    for i in 0..src.len() {
        let j = crowd.add_agent(src.position(i), src.velocity(i), src.params(i));
        crowd.set_pref_velocity(j, src.pref_velocity(i));
    }
    crowd
}

/// A 12 m x 8 m room (walls as line obstacles), a central table and a pillar,
/// six humans walking between waypoints and one driven robot.
fn room() -> (Crowd, Vec<[Vec2; 2]>) {
    let v = Vec2::new;
    let polygons = vec![
        vec![v(0.0, 0.0), v(12.0, 0.0)],
        vec![v(12.0, 0.0), v(12.0, 8.0)],
        vec![v(12.0, 8.0), v(0.0, 8.0)],
        vec![v(0.0, 8.0), v(0.0, 0.0)],
        // Table (counter-clockwise).
        vec![v(5.0, 3.0), v(7.0, 3.0), v(7.0, 5.0), v(5.0, 5.0)],
        // Pillar.
        vec![v(9.0, 1.5), v(9.6, 1.5), v(9.6, 2.1), v(9.0, 2.1)],
    ];
    let obstacles = Arc::new(Obstacles::new(&polygons));
    let mut crowd = Crowd::new(obstacles);
    let params = AgentParams {
        neighbor_dist: 5.0,
        max_neighbors: 6,
        time_horizon: 2.0,
        time_horizon_obst: 1.0,
        radius: 0.3,
        max_speed: 1.2,
    };
    let routes = vec![
        [v(1.0, 1.0), v(11.0, 7.0)],
        [v(11.0, 1.0), v(1.0, 7.0)],
        [v(1.0, 4.0), v(11.0, 4.0)],
        [v(6.0, 1.0), v(6.0, 7.0)],
        [v(2.0, 6.5), v(10.0, 6.5)],
        [v(10.5, 3.0), v(1.5, 2.0)],
    ];
    for r in &routes {
        crowd.add_agent(r[0], Vec2::ZERO, params);
    }
    let robot = crowd.add_agent(v(3.0, 4.0), v(0.5, 0.0), params);
    crowd.set_driven(robot, true);
    crowd.set_cooperative(robot, false);
    (crowd, routes)
}

fn bench_room(c: &mut Criterion) {
    const STEPS: usize = 100;
    let mut group = c.benchmark_group("orca_room_6");
    group.throughput(Throughput::Elements((6 * STEPS) as u64));
    let (mut crowd, routes) = room();
    let mut targets: Vec<usize> = vec![1; routes.len()];
    group.bench_function(format!("{STEPS}_steps"), |b| {
        b.iter(|| {
            for _ in 0..STEPS {
                for (i, r) in routes.iter().enumerate() {
                    let p = crowd.position(i);
                    if (r[targets[i]] - p).length_squared() < 0.25 {
                        targets[i] = 1 - targets[i];
                    }
                    let g = r[targets[i]] - p;
                    crowd.set_pref_velocity(i, g.clamp_length_max(1.0));
                }
                crowd.step(0.1);
            }
            black_box(crowd.position(0))
        })
    });
    // The robot's controller: ORCA for all 7 agents, the robot included, as
    // if it were steered.
    group.throughput(Throughput::Elements(7));
    group.bench_function("compute_velocities", |b| {
        b.iter(|| {
            crowd.compute_velocities(0.1);
            black_box(crowd.new_velocity(6))
        })
    });
    group.finish();
}

criterion_group!(benches, bench_circle, bench_room);
criterion_main!(benches);
