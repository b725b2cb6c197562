//! The mapped path as a network: where the flown path crosses or touches itself, a localized
//! vehicle can switch branches. Nodes are the keyframes plus the junctions (crossings,
//! touches, ends of collinear overlaps); edges are the pieces of mapped segments between
//! them. Shortest localized distances to the goal come from one Dijkstra run.
//!
//! Junctions are found with a spatial hash (a uniform grid of cells about a segment long,
//! hashed into buckets) over the segments' bounding boxes, and decided with exact
//! orientation predicates.

use super::geom::{EnuM, orient, project_on_segment};
use super::path::{MappedPath, PathPos};
use std::cmp::Ordering;
use std::collections::{BinaryHeap, HashMap};

/// The junction network of a mapped path (see the module docs).
#[derive(Debug, Clone)]
pub struct Network {
    /// Position of each node: keyframes first (node `i` is keyframe `i`), then junctions.
    /// A keyframe at the position of an earlier one is that earlier node (its own node is
    /// unused, at an infinite distance).
    node_pos: Vec<EnuM>,
    /// Per representative segment `j`, the nodes on it sorted by parameter, with their
    /// parameter in [0, 1], the segment's two keyframes included:
    /// `seg_list[seg_start[j]..seg_start[j + 1]]`.
    seg_start: Vec<usize>,
    /// See `seg_start`. Only representatives have a list of their own (see `twin`).
    seg_list: Vec<(f64, usize)>,
    /// Per segment, the representative whose list it shares (segments joining the same two
    /// points), empty when every segment is its own; segment numbers fit 32 bits.
    twin: Vec<u32>,
    /// Per segment (with `twin`), whether it runs opposite to its representative.
    flipped: Vec<bool>,
    /// Shortest localized distance from each node to the goal, metres (infinite if none).
    dist_m: Vec<f64>,
    /// Next node towards the goal on a shortest route (`usize::MAX` at the goal).
    next: Vec<usize>,
    /// A segment each node lies on.
    node_seg: Vec<usize>,
    /// The segment of the piece from each node to its `next` node.
    next_seg: Vec<usize>,
    /// The nodes other than the goal, by distance home (stable order for ties), sorted at
    /// the first call of [`Network::nodes_by_dist`] (a million-node sort most answers do not
    /// need).
    by_dist: std::sync::OnceLock<Vec<usize>>,
}

/// Min-heap entry for Dijkstra.
#[derive(PartialEq)]
struct Item(f64, usize);
impl Eq for Item {}
impl PartialOrd for Item {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Item {
    fn cmp(&self, o: &Self) -> Ordering {
        o.0.total_cmp(&self.0).then(o.1.cmp(&self.1))
    }
}

/// The sort key of an interior node `node` at parameter `t` of segment `seg` (both numbers
/// fit 32 bits): the integer order is (segment, `t` by `f64::total_cmp`, node).
fn extra_key(seg: usize, t: f64, node: usize) -> u128 {
    let b = t.to_bits();
    // `total_cmp`'s order as unsigned integers: negatives flipped, positives above them.
    let ordered = if b >> 63 == 1 { !b } else { b | (1 << 63) };
    ((seg as u128) << 96) | (u128::from(ordered) << 32) | (node as u128 & 0xFFFF_FFFF)
}

/// The (parameter, node) of an [`extra_key`].
fn extra_entry(key: u128) -> (f64, usize) {
    let ordered = (key >> 32) as u64;
    let b = if ordered >> 63 == 1 {
        ordered & !(1 << 63)
    } else {
        !ordered
    };
    (f64::from_bits(b), (key & 0xFFFF_FFFF) as usize)
}

/// A keyframe at the point with bit pattern `key`, if any: `by_point` holds
/// `hash << 32 | index` per keyframe, sorted.
fn keyframe_at(by_point: &[u64], pts: &[EnuM], key: (u64, u64)) -> Option<usize> {
    let h = u64::from(point_hash(key));
    let from = by_point.partition_point(|&e| e >> 32 < h);
    by_point[from..]
        .iter()
        .take_while(|&&e| e >> 32 == h)
        .map(|&e| (e & 0xFFFF_FFFF) as usize)
        .find(|&i| point_key(pts[i]) == key)
}

/// A 32-bit hash of a point's bit pattern.
fn point_hash(key: (u64, u64)) -> u32 {
    let h = key.0.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ key.1.wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    (h.wrapping_mul(0xD6E8_FEB8_6659_FD93) >> 32) as u32
}

/// Bit pattern of a point (`-0.0` as `0.0`): equal points, equal keys.
fn point_key(x: EnuM) -> (u64, u64) {
    ((x.x + 0.0).to_bits(), (x.y + 0.0).to_bits())
}

impl Network {
    /// Builds the network of `map`.
    ///
    /// Cost (issue 13: maps of a million keyframes in well under a second): keyframes at
    /// the same point are one node (found by sorting, not hashing); segments joining the
    /// same two points (a lattice flown again and again) are searched for junctions once;
    /// two segments that only share an end point, not collinear, meet nowhere else and are
    /// not tested; node lists and adjacency are flat arrays.
    pub fn new(map: &MappedPath) -> Self {
        let pts = map.points();
        let n = pts.len();
        let segs = n.saturating_sub(1);
        let mut node_pos: Vec<EnuM> = pts.to_vec();
        let mut node_seg: Vec<usize> = (0..n).map(|i| i.saturating_sub(1)).collect();
        let eps = map.snap_eps_m();
        // One node per point: `canon[i]` is the first keyframe at keyframe i's position.
        // Keyframes sorted by a 32-bit hash of their point (then by index), one 64-bit word
        // each (faster than sorting (point, index) tuples: a million-keyframe walk's nodes
        // and twins 96 -> 65 ms); equal points share a hash, and a run of equal hashes is
        // resolved by comparing the points (keyframe indices fit 32 bits, as in
        // `candidate_pairs`).
        let by_point: Vec<u64> = {
            let mut v: Vec<u64> = pts
                .iter()
                .enumerate()
                .map(|(i, &p)| (u64::from(point_hash(point_key(p))) << 32) | i as u64)
                .collect();
            v.sort_unstable();
            v
        };
        let idx_of = |e: u64| (e & 0xFFFF_FFFF) as usize;
        let mut canon: Vec<usize> = (0..n).collect();
        let mut repeated = vec![false; n];
        for run in by_point.chunk_by(|a, b| a >> 32 == b >> 32) {
            if run.len() > 1 {
                // In index order within a run: the first with the same point is canonical.
                for (r, &e) in run.iter().enumerate() {
                    let i = idx_of(e);
                    let key = point_key(pts[i]);
                    if let Some(&f) = run[..r].iter().find(|&&f| point_key(pts[idx_of(f)]) == key) {
                        let first = canon[idx_of(f)];
                        canon[i] = first;
                        repeated[i] = true;
                        repeated[first] = true;
                    }
                }
            }
        }
        // Segments joining the same two points: the first is the representative, the others
        // copy its nodes. Only segments between repeated points can repeat.
        let mut rep: Vec<usize> = (0..segs).collect();
        let mut flipped = vec![false; segs];
        {
            let mut twins: Vec<((usize, usize), usize)> = (0..segs)
                .filter(|&j| repeated[j] && repeated[j + 1])
                .map(|j| {
                    let (a, b) = (canon[j], canon[j + 1]);
                    ((a.min(b), a.max(b)), j)
                })
                .collect();
            twins.sort_unstable();
            for run in twins.chunk_by(|a, b| a.0 == b.0) {
                let first = run[0].1;
                for &(_, j) in &run[1..] {
                    rep[j] = first;
                    flipped[j] = canon[j] != canon[first];
                }
            }
        }
        let reps: Vec<usize> = (0..segs).filter(|&j| rep[j] == j).collect();
        let pairs = candidate_pairs(pts, &reps, 2.0 * eps);
        drop((reps, repeated));
        // The node at a point: a keyframe's (binary search), else a junction made earlier.
        let mut junction_at: HashMap<(u64, u64), usize> = HashMap::new();
        // Interior nodes of the representative segments: (segment, parameter, node).
        // Each as one 128-bit key ordered as (segment, parameter by `total_cmp`, node):
        // a million-keyframe lattice has 1.1 M, sorted faster as integers than as tuples.
        let mut extra: Vec<u128> = Vec::new();
        for (j, k) in pairs.into_iter().map(|(j, k)| (j as usize, k as usize)) {
            let (cj, ck) = ([canon[j], canon[j + 1]], [canon[k], canon[k + 1]]);
            let (p, q) = (pts[j], pts[j + 1]);
            if let Some(shared) = cj.iter().position(|c| ck.contains(c)) {
                // Joined at an end point of both: unless collinear, they meet only there.
                let far_k = if ck[0] == cj[shared] {
                    pts[k + 1]
                } else {
                    pts[k]
                };
                if orient(p, q, far_k) != 0.0 {
                    continue;
                }
            }
            let ends = [(p, cj[0]), (q, cj[1]), (pts[k], ck[0]), (pts[k + 1], ck[1])];
            for &x in contacts(p, q, pts[k], pts[k + 1]).as_slice() {
                // Most contacts are an end point of one of the two (touches, the ends of
                // collinear overlaps): its node without a search.
                let xk = point_key(x);
                let end = ends.iter().find(|e| point_key(e.0) == xk).map(|e| e.1);
                let id = match end {
                    Some(id) => id,
                    None => match keyframe_at(&by_point, pts, xk) {
                        Some(i) => canon[i],
                        None => *junction_at.entry(xk).or_insert_with(|| {
                            node_pos.push(x);
                            node_seg.push(j);
                            node_pos.len() - 1
                        }),
                    },
                };
                if !cj.contains(&id) {
                    extra.push(extra_key(j, param(p, q, x), id));
                }
                if !ck.contains(&id) {
                    extra.push(extra_key(k, param(pts[k], pts[k + 1], x), id));
                }
            }
        }
        // Freed before the lists and the adjacency are built: the allocator hands the pages
        // on instead of faulting in fresh ones (a million-keyframe map: ~40 MB).
        drop((by_point, junction_at));
        extra.sort_unstable();
        // The node lists of the representatives, end points included.
        let mut rep_start = vec![0usize; segs + 1];
        let mut rep_list: Vec<(f64, usize)> = Vec::with_capacity(2 * segs + extra.len());
        let mut e = 0;
        for j in 0..segs {
            rep_start[j] = rep_list.len();
            if rep[j] != j {
                continue;
            }
            let from = rep_list.len();
            rep_list.push((0.0, canon[j]));
            while e < extra.len() && (extra[e] >> 96) as usize == j {
                rep_list.push(extra_entry(extra[e]));
                e += 1;
            }
            rep_list.push((1.0, canon[j + 1]));
            // Sorted by parameter (then node), one entry per node in a row.
            // Nearly always sorted already (the interior nodes come sorted): check first.
            let order =
                |a: &(f64, usize), b: &(f64, usize)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
            if !rep_list[from..].is_sorted_by(|a, b| order(a, b).is_le()) {
                rep_list[from..].sort_by(order);
            }
            let mut w = from;
            for r in from..rep_list.len() {
                if w == from || rep_list[w - 1].1 != rep_list[r].1 {
                    rep_list[w] = rep_list[r];
                    w += 1;
                }
            }
            rep_list.truncate(w);
            if w - from < 2 {
                // A zero-length segment (a repeated keyframe): both ends are the one node.
                rep_list.push((1.0, canon[j + 1]));
            }
        }
        rep_start[segs] = rep_list.len();
        // Adjacency (flat) from the pieces between consecutive nodes of each representative.
        let nodes = node_pos.len();
        let mut degree = vec![0usize; nodes + 1];
        for j in (0..segs).filter(|&j| rep[j] == j) {
            for w in rep_list[rep_start[j]..rep_start[j + 1]].windows(2) {
                degree[w[0].1] += 1;
                degree[w[1].1] += 1;
            }
        }
        let mut adj_start = vec![0usize; nodes + 1];
        for u in 0..nodes {
            adj_start[u + 1] = adj_start[u] + degree[u];
        }
        // The degrees are no longer needed: their table becomes the fill pointers.
        let mut fill = degree;
        fill.copy_from_slice(&adj_start);
        let mut adj: Vec<(usize, f64, usize)> = vec![(0, 0.0, 0); adj_start[nodes]];
        for j in (0..segs).filter(|&j| rep[j] == j) {
            for w in rep_list[rep_start[j]..rep_start[j + 1]].windows(2) {
                let (a, b) = (w[0].1, w[1].1);
                let len = node_pos[a].dist(node_pos[b]);
                adj[fill[a]] = (b, len, j);
                fill[a] += 1;
                adj[fill[b]] = (a, len, j);
                fill[b] += 1;
            }
        }
        // Every segment's list is its representative's, read backwards for a twin flown the
        // other way ([`Network::around`]); no copies (a million-keyframe lattice: ~50 MB).
        let (twin, flipped) = if rep.iter().enumerate().all(|(j, &r)| r == j) {
            (Vec::new(), Vec::new())
        } else {
            (rep.iter().map(|&r| r as u32).collect(), flipped)
        };
        let (seg_start, seg_list) = (rep_start, rep_list);
        let mut dist_m = vec![f64::INFINITY; nodes];
        let mut next = vec![usize::MAX; nodes];
        let mut next_seg = vec![0usize; nodes];
        let mut heap = BinaryHeap::new();
        dist_m[0] = 0.0;
        heap.push(Item(0.0, 0));
        while let Some(Item(d, u)) = heap.pop() {
            if d > dist_m[u] {
                continue;
            }
            for &(v, len, j) in &adj[adj_start[u]..adj_start[u + 1]] {
                let nd = d + len;
                if nd < dist_m[v] {
                    dist_m[v] = nd;
                    next[v] = u;
                    next_seg[v] = j;
                    heap.push(Item(nd, v));
                }
            }
        }
        drop(adj);
        Self {
            node_pos,
            seg_start,
            seg_list,
            twin,
            flipped,
            dist_m,
            next,
            node_seg,
            next_seg,
            by_dist: std::sync::OnceLock::new(),
        }
    }

    /// Number of junctions found (nodes that are not keyframes).
    pub fn junction_count(&self, map: &MappedPath) -> usize {
        self.node_pos.len() - map.points().len()
    }

    /// The two nodes around `at` on its segment, with their parameters.
    fn around(&self, at: &PathPos, map: &MappedPath) -> ((f64, usize), (f64, usize)) {
        let pts = map.points();
        if at.seg + 1 >= pts.len() {
            return ((0.0, 0), (0.0, 0));
        }
        let (r, flip) = if self.twin.is_empty() {
            (at.seg, false)
        } else {
            (self.twin[at.seg] as usize, self.flipped[at.seg])
        };
        let list = &self.seg_list[self.seg_start[r]..self.seg_start[r + 1]];
        let t = param(pts[at.seg], pts[at.seg + 1], at.pos);
        if !flip {
            let i = list
                .partition_point(|&(u, _)| u <= t)
                .clamp(1, list.len() - 1);
            return (list[i - 1], list[i]);
        }
        // The representative's list backwards, parameters `1 - u`: entry k of the reversed
        // list is entry `len - 1 - k` (the same search and rounding as a reversed copy).
        let len = list.len();
        let i = (len - list.partition_point(|&(u, _)| 1.0 - u > t)).clamp(1, len - 1);
        let (x, y) = (list[len - i], list[len - 1 - i]);
        ((1.0 - x.0, x.1), (1.0 - y.0, y.1))
    }

    /// Shortest localized distance from `at` to the goal along the network, metres.
    pub fn dist_home_m(&self, map: &MappedPath, at: &PathPos) -> f64 {
        let ((_, a), (_, b)) = self.around(at, map);
        (self.dist_m[a] + at.pos.dist(self.node_pos[a]))
            .min(self.dist_m[b] + at.pos.dist(self.node_pos[b]))
    }

    /// The shortest localized route from `at` to the goal: waypoints (nodes), without `at`.
    pub fn route_home(&self, map: &MappedPath, at: &PathPos) -> Vec<EnuM> {
        self.route_nodes(map, at)
            .into_iter()
            .map(|u| self.node_pos[u])
            .collect()
    }

    /// The nodes of [`Network::route_home`], without repeated positions.
    pub fn route_nodes(&self, map: &MappedPath, at: &PathPos) -> Vec<usize> {
        self.route_pieces(map, at)
            .into_iter()
            .map(|(u, _)| u)
            .collect()
    }

    /// [`Network::route_nodes`], each with the segment of the piece of route that reaches it.
    fn route_pieces(&self, map: &MappedPath, at: &PathPos) -> Vec<(usize, usize)> {
        let ((_, a), (_, b)) = self.around(at, map);
        let via_a = self.dist_m[a] + at.pos.dist(self.node_pos[a]);
        let via_b = self.dist_m[b] + at.pos.dist(self.node_pos[b]);
        let mut u = if via_a <= via_b { a } else { b };
        let mut out = Vec::new();
        let mut last = at.pos;
        // The first piece runs along the start's own segment; every later one along the
        // segment of the step into its node (also when the node before it was skipped as a
        // repeat of the start, e.g. a junction at a keyframe).
        let mut seg = at.seg;
        while u != usize::MAX {
            let p = self.node_pos[u];
            if p != last {
                out.push((u, seg));
                last = p;
            }
            seg = self.next_seg[u];
            u = self.next[u];
        }
        out
    }

    /// The point `along_m` metres along the shortest route home from `at`, as a position on
    /// the map, with the route nodes passed before it; `None` past the goal.
    pub fn point_along(
        &self,
        map: &MappedPath,
        at: &PathPos,
        along_m: f64,
    ) -> Option<(PathPos, Vec<usize>)> {
        let pieces = self.route_pieces(map, at);
        let mut from = *at;
        let mut left_m = along_m;
        for (k, &(u, seg)) in pieces.iter().enumerate() {
            let to = self.node_pos[u];
            let len = from.pos.dist(to);
            if left_m < len && len > 0.0 {
                let pos = from.pos + (to - from.pos) * (left_m / len);
                let passed = pieces[..k].iter().map(|&(u, _)| u).collect();
                return Some((PathPos { pos, seg }, passed));
            }
            left_m -= len;
            from = self.node_at(u);
        }
        None
    }

    /// Node `u` as a position on the map.
    pub fn node_at(&self, u: usize) -> PathPos {
        PathPos {
            pos: self.node_pos[u],
            seg: self.node_seg[u],
        }
    }

    /// Shortest localized distance from node `u` to the goal, metres.
    pub fn node_dist_m(&self, u: usize) -> f64 {
        self.dist_m[u]
    }

    /// The nodes other than the goal, nearest home (by [`Network::node_dist_m`]) first.
    pub fn nodes_by_dist(&self) -> &[usize] {
        self.by_dist.get_or_init(|| {
            let mut keyed: Vec<(f64, usize)> = (1..self.dist_m.len())
                .map(|u| (self.dist_m[u], u))
                .collect();
            keyed.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            keyed.into_iter().map(|(_, u)| u).collect()
        })
    }

    /// Number of nodes.
    pub fn node_count(&self) -> usize {
        self.node_pos.len()
    }
}

/// Candidate pairs `(a, b)` of segment numbers, `a + 1 < b`, sorted, each once, of the segments `segs` (segment
/// `j` joins `pts[j]` and `pts[j + 1]`): every two of them that come within `pad` of each
/// other are a pair (and others may be). Each segment is cut into pieces no longer than a
/// cell (the mean segment's side) and each piece's box, widened by `pad`, is entered in the
/// cells it covers; cells are hashed into buckets, and segments sharing a bucket are a pair.
/// Linear in the number of segments plus pairs (a million-keyframe walk: ~0.1 s), where an
/// R-tree's bulk load alone took ~0.5 s.
fn candidate_pairs(pts: &[EnuM], segs: &[usize], pad: f64) -> Vec<(u32, u32)> {
    // Cell side in mean segment sides: larger cells, fewer entries (each a random write)
    // but more pairs to test in a bucket (mostly consecutive segments, cheap).
    const CELL_SIDES: f64 = 4.0;
    if segs.len() < 2 {
        return Vec::new();
    }
    let side = |j: usize| {
        let d = pts[j + 1] - pts[j];
        d.x.abs().max(d.y.abs())
    };
    let (mut lo, mut hi) = (pts[segs[0]], pts[segs[0]]);
    for &j in segs {
        for p in [pts[j], pts[j + 1]] {
            lo = EnuM::new(lo.x.min(p.x), lo.y.min(p.y));
            hi = EnuM::new(hi.x.max(p.x), hi.y.max(p.y));
        }
    }
    let extent = (hi.x - lo.x).max(hi.y - lo.y);
    let mean_side = segs.iter().map(|&j| side(j)).sum::<f64>() / segs.len() as f64;
    // At most 2^30 cells a side (cell indices fit the hash), never zero.
    let cell = (CELL_SIDES * mean_side)
        .max(extent / f64::from(1u32 << 30))
        .max(pad)
        .max(f64::MIN_POSITIVE);
    let index = |v: f64, origin: f64| ((v - origin) / cell).floor().max(0.0) as u64;
    // Widened boxes, computed where needed (a stored box per segment was 32 MB of fresh
    // pages on a million-keyframe map, more than the tests it saves).
    let bbox = |j: usize| -> [f64; 4] {
        let (p, q) = (pts[j], pts[j + 1]);
        [
            p.x.min(q.x) - pad,
            p.y.min(q.y) - pad,
            p.x.max(q.x) + pad,
            p.y.max(q.y) + pad,
        ]
    };
    // The number of cell entries (the bucket table is sized to them).
    let pieces_of = |j: usize| ((side(j) / cell).ceil() as usize).clamp(1, 1 << 20);
    let estimate: usize = segs.iter().map(|&j| 2 * pieces_of(j)).sum();
    let bits = (estimate.max(2) as u64)
        .next_power_of_two()
        .trailing_zeros();
    let bucket_of = |cx: u64, cy: u64| -> u32 {
        let h = cx.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ cy.wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
        (h.wrapping_mul(0xD6E8_FEB8_6659_FD93) >> (64 - bits)) as u32
    };
    // (bucket, segment) entries, in segment order.
    let mut entries: Vec<(u32, u32)> = Vec::with_capacity(estimate);
    for &j in segs {
        let (p, q) = (pts[j], pts[j + 1]);
        let pieces = pieces_of(j);
        let mut a = p;
        let mut last = u32::MAX;
        for k in 1..=pieces {
            let b = if k == pieces {
                q
            } else {
                p + (q - p) * (k as f64 / pieces as f64)
            };
            let (x0, x1) = (
                index(a.x.min(b.x) - pad, lo.x),
                index(a.x.max(b.x) + pad, lo.x),
            );
            let (y0, y1) = (
                index(a.y.min(b.y) - pad, lo.y),
                index(a.y.max(b.y) + pad, lo.y),
            );
            for cx in x0..=x1 {
                for cy in y0..=y1 {
                    let bucket = bucket_of(cx, cy);
                    if bucket != last {
                        entries.push((bucket, j as u32));
                        last = bucket;
                    }
                }
            }
            a = b;
        }
    }
    let buckets = 1usize << bits;
    let mut start = vec![0u32; buckets + 1];
    for &(b, _) in &entries {
        start[b as usize + 1] += 1;
    }
    for b in 0..buckets {
        start[b + 1] += start[b];
    }
    // Counting sort into `members`; `start[b]` walks to the start of bucket b + 1, then is
    // shifted back (no second table).
    let mut members = vec![0u32; entries.len()];
    for &(b, i) in &entries {
        members[start[b as usize] as usize] = i;
        start[b as usize] += 1;
    }
    drop(entries);
    for b in (1..=buckets).rev() {
        start[b] = start[b - 1];
    }
    start[0] = 0;
    let overlap =
        |a: &[f64; 4], b: &[f64; 4]| a[0] <= b[2] && b[0] <= a[2] && a[1] <= b[3] && b[1] <= a[3];
    // Buckets longer than this are swept along x (boxes sorted by their west side) instead
    // of testing every two members: a million-keyframe lattice walk puts ~60 segments in a
    // bucket (46 M box tests, all pairs).
    const SWEEP_MIN: usize = 24;
    // Each pair as one key `a << 32 | b` (segment numbers fit 32 bits, as in `members`):
    // sorting a few million integers is several times faster than sorting pairs.
    let key = |a: usize, b: usize| ((a as u64) << 32) | b as u64;
    let mut pairs: Vec<u64> = Vec::new();
    let mut sweep: Vec<([f64; 4], u32)> = Vec::new();
    for b in 0..buckets {
        let list = &members[start[b] as usize..start[b + 1] as usize];
        // In segment order (entered in that order); a segment may be in a bucket more than
        // once (other cells hashed there too), its entries next to each other.
        if list.len() > SWEEP_MIN {
            sweep.clear();
            for (k, &a) in list.iter().enumerate() {
                if k == 0 || list[k - 1] != a {
                    sweep.push((bbox(a as usize), a));
                }
            }
            sweep.sort_unstable_by(|x, y| x.0[0].total_cmp(&y.0[0]));
            for (i, &(ba, a)) in sweep.iter().enumerate() {
                for &(bc, c) in &sweep[i + 1..] {
                    if bc[0] > ba[2] {
                        break; // every later box starts east of this one's end
                    }
                    let (lo, hi) = (a.min(c) as usize, a.max(c) as usize);
                    if hi > lo + 1 && ba[1] <= bc[3] && bc[1] <= ba[3] {
                        pairs.push(key(lo, hi));
                    }
                }
            }
            continue;
        }
        for (k, &a) in list.iter().enumerate() {
            if k > 0 && list[k - 1] == a {
                continue;
            }
            let (ja, ba) = (a as usize, bbox(a as usize));
            for (m, &c) in list.iter().enumerate().skip(k + 1) {
                let jc = c as usize;
                if list[m - 1] == c || jc <= ja + 1 {
                    continue;
                }
                if overlap(&ba, &bbox(jc)) {
                    pairs.push(key(ja, jc));
                }
            }
        }
    }
    pairs.sort_unstable();
    pairs.dedup();
    pairs
        .into_iter()
        .map(|k| ((k >> 32) as u32, k as u32))
        .collect()
}

/// Parameter of `x` along `p..q` (0 at `p`, 1 at `q`).
fn param(p: EnuM, q: EnuM, x: EnuM) -> f64 {
    let d = q - p;
    let l2 = d.norm2();
    if l2 == 0.0 {
        0.0
    } else {
        ((x - p).dot(d) / l2).clamp(0.0, 1.0)
    }
}

/// Where segments `a..b` and `c..d` meet: nothing, one point, or (collinear overlap) the two
/// ends of the overlap. Decided with exact orientations.
fn contacts(a: EnuM, b: EnuM, c: EnuM, d: EnuM) -> Contacts {
    let o1 = orient(a, b, c);
    let o2 = orient(a, b, d);
    let o3 = orient(c, d, a);
    let o4 = orient(c, d, b);
    if o1 == 0.0 && o2 == 0.0 {
        // Collinear: the overlap's ends that lie on both segments (at most two distinct
        // points: the overlap's two ends).
        let mut out = Contacts::default();
        for x in [a, b, c, d] {
            let on_ab = project_on_segment(x, a, b).0 == x;
            let on_cd = project_on_segment(x, c, d).0 == x;
            if on_ab && on_cd && !out.as_slice().contains(&x) {
                out.push(x);
            }
        }
        return out;
    }
    let straddle = |u: f64, v: f64| (u <= 0.0 && v >= 0.0) || (u >= 0.0 && v <= 0.0);
    if !(straddle(o1, o2) && straddle(o3, o4)) {
        return Contacts::default();
    }
    let x = if o1 == 0.0 {
        c
    } else if o2 == 0.0 {
        d
    } else if o3 == 0.0 {
        a
    } else if o4 == 0.0 {
        b
    } else {
        let t = o1 / (o1 - o2);
        c + (d - c) * t
    };
    let mut out = Contacts::default();
    out.push(x);
    out
}

/// Up to two contact points of two segments, without a heap allocation (a million-keyframe
/// lattice tests ~2 M pairs).
#[derive(Debug, Clone, Copy, Default)]
struct Contacts {
    pts: [EnuM; 2],
    len: usize,
}

impl Contacts {
    fn push(&mut self, x: EnuM) {
        // Collinear overlaps have two ends; rounding cannot make a third distinct one, but
        // never write out of bounds.
        if self.len < 2 {
            self.pts[self.len] = x;
            self.len += 1;
        }
    }

    fn as_slice(&self) -> &[EnuM] {
        &self.pts[..self.len]
    }

    #[cfg(test)]
    fn is_empty(&self) -> bool {
        self.len == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(x: f64, y: f64) -> EnuM {
        EnuM::new(x, y)
    }

    #[test]
    fn a_point_along_the_route_names_the_segment_it_lies_on_when_the_start_is_a_junction() {
        // The last segment folds back onto keyframe 2: from there the route home leaves along
        // segment 1, not along the start's own segment 3 (found by the stateless-client
        // property test of issue 13: the launch point was said to lie on segment 3).
        let map =
            MappedPath::new(vec![p(2., 1.), p(2., 2.), p(1., 0.), p(0., 0.), p(1., 0.)]).unwrap();
        let at = PathPos {
            pos: p(1., 0.),
            seg: 3,
        };
        let (on, _) = map.network().point_along(&map, &at, 0.7).unwrap();
        let pts = map.points();
        let off_m = project_on_segment(on.pos, pts[on.seg], pts[on.seg + 1])
            .0
            .dist(on.pos);
        assert!(off_m < 1e-12, "{on:?} is {off_m} m off its segment");
        assert_eq!(on.seg, 1);
    }

    #[test]
    fn a_loop_is_pruned_at_its_crossing() {
        // Goal at the origin; fly east 100 m, a loop north and back across the outbound leg,
        // then on south. The crossing at (50, 0) is a junction.
        let map = MappedPath::new(vec![
            p(0., 0.),
            p(100., 0.),
            p(100., 50.),
            p(50., 50.),
            p(50., -50.),
        ])
        .unwrap();
        let net = Network::new(&map);
        assert_eq!(net.junction_count(&map), 1);
        let at = map.end();
        let d = net.dist_home_m(&map, &at);
        assert!((d - 100.0).abs() < 1e-9, "{d}");
        assert_eq!(net.route_home(&map, &at), vec![p(50., 0.), p(0., 0.)]);
        // Retrace along the polyline: 100 + 50 + 50 + 100 = 300 m.
        assert!((map.way_home_length_m(&at) - 300.0).abs() < 1e-9);
    }

    #[test]
    fn the_spatial_hash_finds_every_pair_that_meets() {
        use rand::{Rng, SeedableRng};
        // Random walks (smooth, on a lattice, with long jumps) and random polygons: every
        // pair of segments that the exact test says meet is a candidate.
        for seed in 0..40u64 {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let n = rng.gen_range(2..300);
            let mut pts = vec![p(0., 0.)];
            for i in 1..n {
                let last = pts[i - 1];
                let next = match seed % 4 {
                    0 => last + p(rng.gen_range(-5.0..5.0), rng.gen_range(-5.0..5.0)),
                    1 => {
                        let d = [p(5., 0.), p(-5., 0.), p(0., 5.), p(0., -5.)];
                        last + d[rng.gen_range(0..4)]
                    }
                    2 if rng.gen_bool(0.05) => p(rng.gen_range(-500.0..500.0), 0.0),
                    2 => last + p(rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0)),
                    _ => p(rng.gen_range(0.0..500.0), rng.gen_range(0.0..500.0)),
                };
                pts.push(next);
            }
            let segs: Vec<usize> = (0..n - 1).collect();
            let map = MappedPath::new(pts.clone()).unwrap();
            let pairs = candidate_pairs(&pts, &segs, 2.0 * map.snap_eps_m());
            assert!(pairs.windows(2).all(|w| w[0] < w[1]), "sorted, each once");
            for a in 0..n - 1 {
                for b in a + 2..n - 1 {
                    if !contacts(pts[a], pts[a + 1], pts[b], pts[b + 1]).is_empty() {
                        assert!(
                            pairs.binary_search(&(a as u32, b as u32)).is_ok(),
                            "seed {seed}: segments {a} and {b} meet, not a candidate pair"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn a_lattice_flown_again_is_one_network() {
        // Out and back along the same lattice edges, then across: the twins share nodes, and
        // the route from the end goes straight back along x = 0.
        let map = MappedPath::new(vec![
            p(0., 0.),
            p(0., 10.),
            p(10., 10.),
            p(0., 10.),
            p(0., 0.),
            p(0., 10.),
            p(0., 20.),
            p(5., 20.),
            p(5., 5.),
            p(-5., 5.),
        ])
        .unwrap();
        let net = Network::new(&map);
        let at = map.end();
        // From (-5, 5): to (0, 5) on x = 0 (a junction), then 5 m home.
        assert!((net.dist_home_m(&map, &at) - 10.0).abs() < 1e-9);
        assert_eq!(net.route_home(&map, &at), vec![p(0., 5.), p(0., 0.)]);
    }

    #[test]
    fn collinear_overlaps_are_junctions() {
        let map = MappedPath::new(vec![
            p(0., 0.),
            p(30., 0.),
            p(30., 10.),
            p(10., 10.),
            p(10., 0.),
            p(20., 0.),
        ])
        .unwrap();
        let net = Network::new(&map);
        let at = map.end();
        assert!((net.dist_home_m(&map, &at) - 20.0).abs() < 1e-9);
    }
}
