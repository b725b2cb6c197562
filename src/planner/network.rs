//! The mapped path as a network: where the flown path crosses or touches itself, a localized
//! vehicle can switch branches. Nodes are the keyframes plus the junctions (crossings,
//! touches, ends of collinear overlaps); edges are the pieces of mapped segments between
//! them. Shortest localized distances to the goal come from one Dijkstra run.
//!
//! Junctions are found with an R-tree (`rstar`) over the segments' bounding boxes, and decided
//! with exact orientation predicates.

use super::geom::{EnuM, orient, project_on_segment};
use super::path::{MappedPath, PathPos};
use rstar::{AABB, RTree, RTreeObject};
use std::cmp::Ordering;
use std::collections::{BinaryHeap, HashMap};

/// A segment's bounding box in the R-tree.
struct SegBox {
    seg: usize,
    aabb: AABB<[f64; 2]>,
}

impl RTreeObject for SegBox {
    type Envelope = AABB<[f64; 2]>;
    fn envelope(&self) -> Self::Envelope {
        self.aabb
    }
}

/// The junction network of a mapped path (see the module docs).
#[derive(Debug, Clone)]
pub struct Network {
    /// Position of each node: keyframes first (node `i` is keyframe `i`), then junctions.
    node_pos: Vec<EnuM>,
    /// Per segment: the nodes on it, sorted by parameter, with their parameter in [0, 1]
    /// (the segment's two keyframes included).
    seg_nodes: Vec<Vec<(f64, usize)>>,
    /// Shortest localized distance from each node to the goal, metres (infinite if none).
    dist_m: Vec<f64>,
    /// Next node towards the goal on a shortest route (`usize::MAX` at the goal).
    next: Vec<usize>,
    /// A segment each node lies on.
    node_seg: Vec<usize>,
    /// The segment of the piece from each node to its `next` node.
    next_seg: Vec<usize>,
    /// The nodes other than the goal, by distance home (stable order for ties).
    by_dist: Vec<usize>,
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

impl Network {
    /// Builds the network of `map`.
    pub fn new(map: &MappedPath) -> Self {
        let pts = map.points();
        let n = pts.len();
        let segs = n.saturating_sub(1);
        let mut node_pos: Vec<EnuM> = pts.to_vec();
        let mut node_seg: Vec<usize> = (0..n).map(|i| i.saturating_sub(1)).collect();
        let mut seg_nodes: Vec<Vec<(f64, usize)>> =
            (0..segs).map(|j| vec![(0.0, j), (1.0, j + 1)]).collect();
        let eps = map.snap_eps_m();
        // Boxes widened by the rounding length: two segments within it of each other are a
        // candidate pair (the exact test in `contacts` decides).
        let boxes: Vec<SegBox> = (0..segs)
            .map(|j| {
                let (p, q) = (pts[j], pts[j + 1]);
                SegBox {
                    seg: j,
                    aabb: AABB::from_corners(
                        [p.x.min(q.x) - eps, p.y.min(q.y) - eps],
                        [p.x.max(q.x) + eps, p.y.max(q.y) + eps],
                    ),
                }
            })
            .collect();
        let tree = RTree::bulk_load(boxes);
        // Candidate pairs from one simultaneous walk of the tree against itself (much faster
        // than a query per segment), each pair once, in a fixed order (node numbers, and so
        // ties between equal routes, do not depend on the tree's layout).
        let mut pairs: Vec<(usize, usize)> = tree
            .intersection_candidates_with_other_tree(&tree)
            .filter_map(|(a, b)| (b.seg > a.seg + 1).then_some((a.seg, b.seg)))
            .collect();
        pairs.sort_unstable();
        drop(tree);
        // One node per point: a junction at a point already a node (a keyframe, or where
        // other segments met) is that node, so a point where k segments meet makes one node,
        // not k (k - 1) / 2 (lattice-like maps meet at the same points again and again).
        let key = |x: EnuM| ((x.x + 0.0).to_bits(), (x.y + 0.0).to_bits());
        let mut node_at_point: HashMap<(u64, u64), usize> = HashMap::with_capacity(n);
        for (i, &p) in pts.iter().enumerate() {
            node_at_point.entry(key(p)).or_insert(i);
        }
        for (j, k) in pairs {
            let (p, q) = (pts[j], pts[j + 1]);
            for x in contacts(p, q, pts[k], pts[k + 1]) {
                let id = *node_at_point.entry(key(x)).or_insert_with(|| {
                    node_pos.push(x);
                    node_seg.push(j);
                    node_pos.len() - 1
                });
                seg_nodes[j].push((param(p, q, x), id));
                seg_nodes[k].push((param(pts[k], pts[k + 1], x), id));
            }
        }
        for list in &mut seg_nodes {
            list.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            list.dedup_by_key(|e| e.1);
        }
        // Adjacency from the pieces between consecutive nodes of each segment.
        let mut adj: Vec<Vec<(usize, f64, usize)>> = vec![Vec::new(); node_pos.len()];
        for (j, list) in seg_nodes.iter().enumerate() {
            for w in list.windows(2) {
                let (a, b) = (w[0].1, w[1].1);
                let len = node_pos[a].dist(node_pos[b]);
                adj[a].push((b, len, j));
                adj[b].push((a, len, j));
            }
        }
        let mut dist_m = vec![f64::INFINITY; node_pos.len()];
        let mut next = vec![usize::MAX; node_pos.len()];
        let mut next_seg = vec![0usize; node_pos.len()];
        let mut heap = BinaryHeap::new();
        dist_m[0] = 0.0;
        heap.push(Item(0.0, 0));
        while let Some(Item(d, u)) = heap.pop() {
            if d > dist_m[u] {
                continue;
            }
            for &(v, len, j) in &adj[u] {
                let nd = d + len;
                if nd < dist_m[v] {
                    dist_m[v] = nd;
                    next[v] = u;
                    next_seg[v] = j;
                    heap.push(Item(nd, v));
                }
            }
        }
        let mut by_dist: Vec<usize> = (1..node_pos.len()).collect();
        by_dist.sort_by(|&a, &b| dist_m[a].total_cmp(&dist_m[b]));
        Self {
            node_pos,
            seg_nodes,
            dist_m,
            next,
            node_seg,
            next_seg,
            by_dist,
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
        let list = &self.seg_nodes[at.seg];
        let t = param(pts[at.seg], pts[at.seg + 1], at.pos);
        let i = list
            .partition_point(|&(u, _)| u <= t)
            .clamp(1, list.len() - 1);
        (list[i - 1], list[i])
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
        &self.by_dist
    }

    /// Number of nodes.
    pub fn node_count(&self) -> usize {
        self.node_pos.len()
    }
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
fn contacts(a: EnuM, b: EnuM, c: EnuM, d: EnuM) -> Vec<EnuM> {
    let o1 = orient(a, b, c);
    let o2 = orient(a, b, d);
    let o3 = orient(c, d, a);
    let o4 = orient(c, d, b);
    if o1 == 0.0 && o2 == 0.0 {
        // Collinear: the overlap's ends that lie on both segments.
        let mut out: Vec<EnuM> = Vec::new();
        for x in [a, b, c, d] {
            let on_ab = project_on_segment(x, a, b).0 == x;
            let on_cd = project_on_segment(x, c, d).0 == x;
            if on_ab && on_cd && !out.contains(&x) {
                out.push(x);
            }
        }
        return out;
    }
    let straddle = |u: f64, v: f64| (u <= 0.0 && v >= 0.0) || (u >= 0.0 && v <= 0.0);
    if !(straddle(o1, o2) && straddle(o3, o4)) {
        return Vec::new();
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
    vec![x]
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
