//! Procedural scene families.
//!
//! Both families are built from the same parts — axis-aligned walls with
//! doorways, rooms from a binary space partition, furniture placed by
//! rejection sampling — with different distributions (`FamilyParams`), so
//! the zero-shot family differs in statistics, not in code paths. The
//! measured distributions are tabulated in `env/README.md`
//! (`navthinker scene stats` regenerates them).

use glam::Vec2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{Family, Prism, PrismKind, ProceduralId, Room, Scene, SceneId};

/// Distributions of one family. Ranges are uniform `[lo, hi)`.
#[derive(Debug, Clone, Copy)]
struct FamilyParams {
    extent_x: (f32, f32),
    extent_y: (f32, f32),
    ceiling: (f32, f32),
    wall_thickness: (f32, f32),
    door_width: (f32, f32),
    /// Rooms of the partition (apartments) or per corridor side block (buildings).
    rooms: (usize, usize),
    min_room: f32,
    /// Furniture items per m² of room floor.
    clutter: (f32, f32),
    /// Corridor width; `None` for apartments.
    corridor: Option<(f32, f32)>,
    /// Probability that furniture is rotated by an arbitrary angle (else axis-aligned).
    free_rotation: f64,
}

fn params(family: Family) -> FamilyParams {
    match family {
        Family::Hm3dLike => FamilyParams {
            extent_x: (8.0, 14.0),
            extent_y: (6.0, 11.0),
            ceiling: (2.4, 2.8),
            wall_thickness: (0.10, 0.15),
            door_width: (0.8, 1.1),
            rooms: (3, 7),
            min_room: 2.4,
            clutter: (0.06, 0.10),
            corridor: None,
            free_rotation: 0.15,
        },
        Family::Mp3dLike => FamilyParams {
            extent_x: (16.0, 28.0),
            extent_y: (12.0, 20.0),
            ceiling: (2.6, 3.4),
            wall_thickness: (0.15, 0.25),
            door_width: (0.9, 1.4),
            rooms: (2, 5),
            min_room: 2.6,
            clutter: (0.10, 0.16),
            corridor: Some((1.6, 2.4)),
            free_rotation: 0.4,
        },
    }
}

/// Seed of a scene: FNV-1a over its id string, so every `(family, split,
/// index)` has its own stream and splits never share a scene.
fn seed(id: ProceduralId) -> u64 {
    crate::fnv1a(id.to_string().as_bytes())
}

/// An opening along a wall line: `[lo, hi]` in the wall's running coordinate.
#[derive(Debug, Clone, Copy)]
struct Opening {
    lo: f32,
    hi: f32,
}

/// An axis-aligned wall line at `at` (x for vertical, y for horizontal) from
/// `from` to `to`, with doorways.
#[derive(Debug, Clone)]
struct WallLine {
    vertical: bool,
    at: f32,
    from: f32,
    to: f32,
    openings: Vec<Opening>,
}

impl WallLine {
    fn point(&self, along: f32) -> Vec2 {
        if self.vertical { Vec2::new(self.at, along) } else { Vec2::new(along, self.at) }
    }
}

struct Builder {
    rng: ChaCha8Rng,
    p: FamilyParams,
    walls: Vec<WallLine>,
    thickness: f32,
    furniture: Vec<Prism>,
    /// Rectangles that must stay free: the approach of every doorway.
    keep_out: Vec<(Vec2, Vec2)>,
    door_widths: Vec<f32>,
    ceiling: f32,
}

#[derive(Debug, Clone, Copy)]
struct Rect {
    min: Vec2,
    max: Vec2,
}

impl Rect {
    fn size(&self) -> Vec2 {
        self.max - self.min
    }
    fn area(&self) -> f32 {
        self.size().x * self.size().y
    }
}

impl Builder {
    fn range(&mut self, r: (f32, f32)) -> f32 {
        self.rng.random_range(r.0..r.1)
    }

    /// Whether a wall meeting line `w` at coordinate `along` would cut one of its doorways.
    fn cuts_door(&self, vertical: bool, at: f32, lo: f32, hi: f32) -> bool {
        // A new wall perpendicular to `vertical` lines, running at coordinate `at`, spanning [lo, hi].
        self.walls.iter().any(|w| {
            w.vertical != vertical
                && (w.at - lo).abs().min((w.at - hi).abs()) < 1e-3
                && w.openings.iter().any(|o| at > o.lo - 0.35 && at < o.hi + 0.35)
        })
    }

    /// Adds a doorway on `wall` somewhere in `[lo, hi]`, away from its ends.
    fn add_door(&mut self, wall: usize, lo: f32, hi: f32) {
        let width = self.range(self.p.door_width);
        let margin = 0.25 + self.thickness;
        if hi - lo < width + 2.0 * margin {
            return;
        }
        let start = self.rng.random_range(lo + margin..hi - margin - width);
        let w = &mut self.walls[wall];
        w.openings.push(Opening { lo: start, hi: start + width });
        // Keep a 1 m deep approach free on both sides of the doorway.
        let (a, b) = (w.point(start - 0.15), w.point(start + width + 0.15));
        let n = if w.vertical { Vec2::X } else { Vec2::Y };
        self.keep_out.push((a.min(b) - n * 1.0, a.max(b) + n * 1.0));
        self.door_widths.push(width);
    }

    /// Splits `rooms` by binary partition until `target` leaves; every split
    /// wall gets a doorway, so the leaves stay connected.
    fn partition(&mut self, mut rooms: Vec<Rect>, target: usize) -> Vec<Rect> {
        let min_room = self.p.min_room;
        for _ in 0..target * 4 {
            if rooms.len() >= target {
                break;
            }
            // Split the largest room that can still hold two.
            let Some((k, _)) = rooms
                .iter()
                .enumerate()
                .filter(|(_, r)| r.size().max_element() >= 2.0 * min_room)
                .max_by(|a, b| a.1.area().total_cmp(&b.1.area()))
            else {
                break;
            };
            let r = rooms[k];
            let s = r.size();
            let vertical =
                if (s.x - s.y).abs() < 1.0 { self.rng.random_bool(0.5) } else { s.x > s.y };
            let (lo, hi) = if vertical { (r.min.x, r.max.x) } else { (r.min.y, r.max.y) };
            if hi - lo < 2.0 * min_room {
                continue;
            }
            let (plo, phi) = if vertical { (r.min.y, r.max.y) } else { (r.min.x, r.max.x) };
            let mut placed = None;
            for _ in 0..8 {
                let at = self.rng.random_range(lo + min_room..hi - min_room);
                if !self.cuts_door(vertical, at, plo, phi) {
                    placed = Some(at);
                    break;
                }
            }
            let Some(at) = placed else { continue };
            self.walls.push(WallLine { vertical, at, from: plo, to: phi, openings: vec![] });
            let wi = self.walls.len() - 1;
            self.add_door(wi, plo, phi);
            let (a, b) = if vertical {
                (
                    Rect { min: r.min, max: Vec2::new(at, r.max.y) },
                    Rect { min: Vec2::new(at, r.min.y), max: r.max },
                )
            } else {
                (
                    Rect { min: r.min, max: Vec2::new(r.max.x, at) },
                    Rect { min: Vec2::new(r.min.x, at), max: r.max },
                )
            };
            rooms[k] = a;
            rooms.push(b);
        }
        rooms
    }

    /// Solid pieces of every wall line (openings removed) as prisms.
    fn wall_prisms(&self) -> Vec<Prism> {
        let h = self.thickness * 0.5;
        let mut out = Vec::new();
        for w in &self.walls {
            let mut cuts: Vec<Opening> = w.openings.clone();
            cuts.sort_by(|a, b| a.lo.total_cmp(&b.lo));
            let mut cur = w.from - h;
            let mut pieces = Vec::new();
            for o in cuts {
                pieces.push((cur, o.lo));
                cur = o.hi;
            }
            pieces.push((cur, w.to + h));
            for (a, b) in pieces.into_iter().filter(|(a, b)| b - a > 1e-3) {
                let (lo, hi) = if w.vertical {
                    (Vec2::new(w.at - h, a), Vec2::new(w.at + h, b))
                } else {
                    (Vec2::new(a, w.at - h), Vec2::new(b, w.at + h))
                };
                out.push(Prism::aabb(lo, hi, self.ceiling, PrismKind::Wall));
            }
        }
        out
    }

    /// Places furniture in the interior `room` (wall thickness already removed).
    fn furnish(&mut self, room: Rect, corridor: bool) {
        let area = room.area();
        let density = self.range(self.p.clutter) * if corridor { 0.3 } else { 1.0 };
        let count = (area * density).round() as usize;
        let mut placed = 0;
        for _ in 0..count * 12 {
            if placed >= count {
                break;
            }
            let item = if corridor {
                corridor_item(&mut self.rng, self.ceiling)
            } else {
                room_item(&mut self.rng, self.ceiling)
            };
            let Some(prism) = self.place(room, item) else { continue };
            self.furniture.push(prism);
            placed += 1;
        }
    }

    fn place(&mut self, room: Rect, item: Item) -> Option<Prism> {
        let half = item.size * 0.5;
        let (c, yaw) = if item.against_wall {
            // Long side against one of the four walls of the room.
            let side = self.rng.random_range(0..4u32);
            let (hx, hy) = (half.x, half.y);
            let along =
                |r: &mut ChaCha8Rng, lo: f32, hi: f32| (lo < hi).then(|| r.random_range(lo..hi));
            let gap = 0.02;
            match side {
                0 => (
                    Vec2::new(
                        along(&mut self.rng, room.min.x + hx, room.max.x - hx)?,
                        room.min.y + hy + gap,
                    ),
                    0.0,
                ),
                1 => (
                    Vec2::new(
                        along(&mut self.rng, room.min.x + hx, room.max.x - hx)?,
                        room.max.y - hy - gap,
                    ),
                    0.0,
                ),
                2 => (
                    Vec2::new(
                        room.min.x + hy + gap,
                        along(&mut self.rng, room.min.y + hx, room.max.y - hx)?,
                    ),
                    std::f32::consts::FRAC_PI_2,
                ),
                _ => (
                    Vec2::new(
                        room.max.x - hy - gap,
                        along(&mut self.rng, room.min.y + hx, room.max.y - hx)?,
                    ),
                    std::f32::consts::FRAC_PI_2,
                ),
            }
        } else {
            let inset = half.max_element() + 0.55;
            if room.size().x < 2.0 * inset || room.size().y < 2.0 * inset {
                return None;
            }
            let c = Vec2::new(
                self.rng.random_range(room.min.x + inset..room.max.x - inset),
                self.rng.random_range(room.min.y + inset..room.max.y - inset),
            );
            let yaw = if self.rng.random_bool(self.p.free_rotation) {
                self.rng.random_range(0.0..std::f32::consts::PI)
            } else {
                (self.rng.random_range(0..2u32) as f32) * std::f32::consts::FRAC_PI_2
            };
            (c, yaw)
        };
        let prism = Prism::oriented_box(c, half, yaw, item.height, PrismKind::Furniture);
        let (lo, hi) = prism.bbox();
        if lo.x < room.min.x - 1e-3
            || lo.y < room.min.y - 1e-3
            || hi.x > room.max.x + 1e-3
            || hi.y > room.max.y + 1e-3
        {
            return None;
        }
        // Leave a robot-sized passage (0.6 m) between items and keep doorways clear.
        let clear = 0.6;
        let blocked = self.furniture.iter().any(|f| {
            let (a, b) = f.bbox();
            lo.x < b.x + clear && hi.x > a.x - clear && lo.y < b.y + clear && hi.y > a.y - clear
        }) || self
            .keep_out
            .iter()
            .any(|(a, b)| lo.x < b.x && hi.x > a.x && lo.y < b.y && hi.y > a.y);
        (!blocked).then_some(prism)
    }
}

#[derive(Debug, Clone, Copy)]
struct Item {
    size: Vec2,
    height: f32,
    against_wall: bool,
}

/// Household furniture: (footprint ranges, height range, against a wall).
fn room_item(rng: &mut ChaCha8Rng, ceiling: f32) -> Item {
    let mut u = |a: f32, b: f32| rng.random_range(a..b);
    let kind = u(0.0, 1.0);
    let (size, height, wall) = if kind < 0.18 {
        (Vec2::new(u(0.8, 1.6), u(0.6, 0.9)), u(0.70, 0.78), false) // table
    } else if kind < 0.30 {
        (Vec2::new(u(1.9, 2.1), u(1.4, 1.8)), u(0.45, 0.60), true) // bed
    } else if kind < 0.45 {
        (Vec2::new(u(1.6, 2.2), u(0.8, 0.95)), u(0.80, 0.90), true) // sofa
    } else if kind < 0.62 {
        (Vec2::new(u(0.8, 1.6), u(0.4, 0.6)), u(1.8, 2.2).min(ceiling), true) // wardrobe / cabinet
    } else if kind < 0.74 {
        (Vec2::new(u(0.8, 1.2), u(0.3, 0.4)), u(1.6, 2.0).min(ceiling), true) // shelf
    } else if kind < 0.84 {
        (Vec2::new(u(1.5, 2.4), u(0.55, 0.65)), u(0.88, 0.92), true) // counter
    } else {
        let s = u(0.4, 0.55);
        (Vec2::new(s, s), u(0.45, 0.95), false) // chair / stool / side table
    };
    Item { size, height, against_wall: wall }
}

/// Corridor clutter: plants, benches, pillars.
fn corridor_item(rng: &mut ChaCha8Rng, ceiling: f32) -> Item {
    let mut u = |a: f32, b: f32| rng.random_range(a..b);
    let kind = u(0.0, 1.0);
    if kind < 0.4 {
        let s = u(0.35, 0.5);
        Item { size: Vec2::new(s, s), height: u(0.6, 1.4), against_wall: true } // plant
    } else if kind < 0.7 {
        Item {
            size: Vec2::new(u(1.0, 1.6), u(0.4, 0.5)),
            height: u(0.42, 0.48),
            against_wall: true,
        } // bench
    } else {
        let s = u(0.3, 0.45);
        Item { size: Vec2::new(s, s), height: ceiling, against_wall: true } // pillar
    }
}

/// Builds scene `id`; the same id gives the same scene on every machine.
pub fn generate(id: ProceduralId) -> Scene {
    let p = params(id.family);
    let mut rng = ChaCha8Rng::seed_from_u64(seed(id));
    let size = Vec2::new(
        rng.random_range(p.extent_x.0..p.extent_x.1),
        rng.random_range(p.extent_y.0..p.extent_y.1),
    );
    let ceiling = rng.random_range(p.ceiling.0..p.ceiling.1);
    let thickness = rng.random_range(p.wall_thickness.0..p.wall_thickness.1);
    let mut b = Builder {
        rng,
        p,
        walls: Vec::new(),
        thickness,
        furniture: Vec::new(),
        keep_out: Vec::new(),
        door_widths: Vec::new(),
        ceiling,
    };
    // Outer walls: centre lines half a thickness inside the bounds.
    let h = thickness * 0.5;
    let (lo, hi) = (Vec2::splat(h), size - h);
    b.outer_walls(lo, hi);
    let whole = Rect { min: lo, max: hi };
    let rooms = match p.corridor {
        None => b.apartment_rooms(whole),
        Some(cw) => b.building_rooms(whole, cw),
    };
    // Interior rectangles (walls removed), then furniture.
    let interiors: Vec<(Rect, bool)> =
        rooms.iter().map(|(r, c)| (Rect { min: r.min + h, max: r.max - h }, *c)).collect();
    for &(r, corridor) in &interiors {
        b.furnish(r, corridor);
    }
    let mut prisms = b.wall_prisms();
    prisms.append(&mut b.furniture);
    Scene {
        id: SceneId::Procedural(id),
        min: Vec2::ZERO,
        max: size,
        ceiling_height: ceiling,
        prisms,
        rooms: interiors.iter().map(|(r, _)| Room { min: r.min, max: r.max }).collect(),
        doors: b.door_widths,
    }
}

impl Builder {
    /// The four outer wall lines of the rectangle `lo`–`hi`.
    fn outer_walls(&mut self, lo: Vec2, hi: Vec2) {
        for (vertical, at, from, to) in [
            (false, lo.y, lo.x, hi.x),
            (false, hi.y, lo.x, hi.x),
            (true, lo.x, lo.y, hi.y),
            (true, hi.x, lo.y, hi.y),
        ] {
            self.walls.push(WallLine { vertical, at, from, to, openings: vec![] });
        }
    }

    /// An apartment's rooms: `whole` split by binary partition.
    fn apartment_rooms(&mut self, whole: Rect) -> Vec<(Rect, bool)> {
        let target = self.rng.random_range(self.p.rooms.0..=self.p.rooms.1);
        self.partition(vec![whole], target).into_iter().map(|r| (r, false)).collect()
    }

    /// A building's rooms: a corridor of width in `cw` (flagged `true`) and
    /// the rooms of the blocks on both sides of it.
    fn building_rooms(&mut self, whole: Rect, cw: (f32, f32)) -> Vec<(Rect, bool)> {
        let (lo, hi) = (whole.min, whole.max);
        let mut rooms: Vec<(Rect, bool)> = Vec::new();
        // A corridor along the long axis, rooms on both sides, each room with a door on it.
        let width = self.range(cw);
        let y0 =
            self.rng.random_range(lo.y + 0.35 * (hi.y - lo.y)..lo.y + 0.65 * (hi.y - lo.y) - width);
        let y1 = y0 + width;
        self.walls.push(WallLine {
            vertical: false,
            at: y0,
            from: lo.x,
            to: hi.x,
            openings: vec![],
        });
        self.walls.push(WallLine {
            vertical: false,
            at: y1,
            from: lo.x,
            to: hi.x,
            openings: vec![],
        });
        let (south_wall, north_wall) = (self.walls.len() - 2, self.walls.len() - 1);
        rooms.push((Rect { min: Vec2::new(lo.x, y0), max: Vec2::new(hi.x, y1) }, true));
        for (block, wall) in [
            (Rect { min: lo, max: Vec2::new(hi.x, y0) }, south_wall),
            (Rect { min: Vec2::new(lo.x, y1), max: hi }, north_wall),
        ] {
            self.block_rooms(block, wall, &mut rooms);
        }
        rooms
    }

    /// Adds to `rooms` the rooms of one block beside the corridor: strips,
    /// each with a door on the corridor wall `wall`, some partitioned further.
    fn block_rooms(&mut self, block: Rect, wall: usize, rooms: &mut Vec<(Rect, bool)>) {
        // Cut the block into strips along the corridor, then partition some strips further.
        let strips = ((block.size().x / self.range((4.0, 6.5))).round() as usize).max(2);
        let mut cuts = vec![block.min.x];
        for k in 1..strips {
            cuts.push(
                block.min.x + block.size().x * k as f32 / strips as f32 + self.range((-0.4, 0.4)),
            );
        }
        cuts.push(block.max.x);
        for w in cuts.windows(2) {
            let strip =
                Rect { min: Vec2::new(w[0], block.min.y), max: Vec2::new(w[1], block.max.y) };
            if w[0] > block.min.x {
                self.walls.push(WallLine {
                    vertical: true,
                    at: w[0],
                    from: block.min.y,
                    to: block.max.y,
                    openings: vec![],
                });
            }
            // Door from the strip to the corridor; partition splits then keep it connected.
            self.add_door(wall, w[0], w[1]);
            let target = self.rng.random_range(1..=self.p.rooms.1.min(3));
            for r in self.partition(vec![strip], target) {
                rooms.push((r, false));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::FreeMask;
    use crate::scene::Split;

    fn id(f: Family, s: Split, i: u32) -> ProceduralId {
        ProceduralId { family: f, split: s, index: i }
    }

    #[test]
    fn deterministic_and_split_dependent() {
        let a = generate(id(Family::Hm3dLike, Split::Val, 3));
        let b = generate(id(Family::Hm3dLike, Split::Val, 3));
        assert_eq!(a.prisms, b.prisms);
        let c = generate(id(Family::Hm3dLike, Split::Train, 3));
        assert_ne!(a.prisms, c.prisms);
    }

    #[test]
    fn most_of_the_floor_is_one_connected_component() {
        for f in Family::ALL {
            for i in 0..12 {
                let s = generate(id(f, Split::Train, i));
                let m = FreeMask::new(&s, 0.05, 0.25);
                let comps = m.components();
                let free: usize = comps.iter().map(Vec::len).sum();
                let frac = comps[0].len() as f32 / free as f32;
                assert!(
                    frac > 0.9,
                    "{}: largest component holds {frac:.2} of the free floor",
                    s.id
                );
                assert!(s.rooms.len() >= 3, "{}: {} rooms", s.id, s.rooms.len());
            }
        }
    }

    #[test]
    fn families_differ_in_size() {
        let area = |f| {
            (0..20)
                .map(|i| {
                    let s = generate(id(f, Split::Val, i));
                    s.extent().x * s.extent().y
                })
                .sum::<f32>()
                / 20.0
        };
        assert!(area(Family::Mp3dLike) > 2.0 * area(Family::Hm3dLike));
    }
}
