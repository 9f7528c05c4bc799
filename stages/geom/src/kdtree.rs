//! An exact 3-D k-d tree for nearest-neighbour queries (the role of scipy's cKDTree and open3d's
//! KDTreeFlann in pi3's evaluation).
//!
//! Median split on the axis of largest extent, leaf buckets, depth-first search with pruning.
//! Distances are squared Euclidean in f64, summed as `dx^2 + dy^2 + dz^2` in that order (as
//! cKDTree does), so they are reproducible bit for bit.

/// Points per leaf: small enough that leaves stay cheap to scan, large enough to keep the tree
/// shallow.
const LEAF_SIZE: usize = 12;

#[derive(Debug, Clone)]
enum Node {
    Leaf {
        start: usize,
        end: usize,
    },
    Inner {
        axis: usize,
        split: f64,
        left: usize,
        right: usize,
    },
}

/// A static k-d tree over a copy of the points (stored in leaf order for locality).
#[derive(Debug, Clone)]
pub struct KdTree {
    points: Vec<[f64; 3]>,
    /// `index[i]` is the caller's index of `points[i]`.
    index: Vec<usize>,
    nodes: Vec<Node>,
}

/// Squared Euclidean distance, in the squared unit of the coordinates.
#[inline]
pub fn sq_dist(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    let dz = a[2] - b[2];
    dx * dx + dy * dy + dz * dz
}

/// Orders neighbour candidates by (squared distance, index); `total_cmp` keeps it a total order
/// even if a coordinate is NaN.
#[inline]
fn less(a: (f64, usize), b: (f64, usize)) -> bool {
    match a.0.total_cmp(&b.0) {
        std::cmp::Ordering::Less => true,
        std::cmp::Ordering::Greater => false,
        std::cmp::Ordering::Equal => a.1 < b.1,
    }
}

impl KdTree {
    /// Builds the tree over `points` (any unit; the index of a point is its position in the
    /// slice). O(n log n). Non-finite coordinates do not panic but make results unspecified.
    pub fn build(points: &[[f64; 3]]) -> Self {
        let mut order: Vec<usize> = (0..points.len()).collect();
        let mut nodes = Vec::new();
        if !points.is_empty() {
            Self::build_node(points, &mut order, 0, &mut nodes);
        }
        KdTree {
            points: order.iter().map(|&i| points[i]).collect(),
            index: order,
            nodes,
        }
    }

    /// Builds the subtree over `order[..]` (which starts at `offset` in the full order) and
    /// returns its node id.
    fn build_node(
        points: &[[f64; 3]],
        order: &mut [usize],
        offset: usize,
        nodes: &mut Vec<Node>,
    ) -> usize {
        let id = nodes.len();
        let n = order.len();
        if n <= LEAF_SIZE {
            nodes.push(Node::Leaf {
                start: offset,
                end: offset + n,
            });
            return id;
        }
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for &i in order.iter() {
            for a in 0..3 {
                lo[a] = lo[a].min(points[i][a]);
                hi[a] = hi[a].max(points[i][a]);
            }
        }
        let axis = (0..3)
            .max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b])))
            .unwrap_or(0);
        let mid = n / 2;
        order.select_nth_unstable_by(mid, |&i, &j| points[i][axis].total_cmp(&points[j][axis]));
        // Left holds coordinates <= split and right >= split, which is all the search's
        // pruning bound needs (duplicates of the split value may sit on either side).
        let split = points[order[mid]][axis];
        nodes.push(Node::Leaf { start: 0, end: 0 });
        let (l, r) = order.split_at_mut(mid);
        let left = Self::build_node(points, l, offset, nodes);
        let right = Self::build_node(points, r, offset + mid, nodes);
        nodes[id] = Node::Inner {
            axis,
            split,
            left,
            right,
        };
        id
    }

    /// Number of points in the tree.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether the tree holds no points.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The nearest point to `q`: `(index, |q - p|^2)` in the squared unit of the coordinates;
    /// among equidistant points the smallest index. `None` for an empty tree.
    pub fn nearest(&self, q: [f64; 3]) -> Option<(usize, f64)> {
        self.knn(q, 1).into_iter().next()
    }

    /// The `min(k, n)` nearest points to `q` as `(index, squared distance)`, sorted by distance
    /// and then by index. Exact: a subtree is skipped only when its splitting plane is strictly
    /// farther than the current k-th candidate, so ties are resolved by index as in brute force.
    pub fn knn(&self, q: [f64; 3], k: usize) -> Vec<(usize, f64)> {
        let k = k.min(self.len());
        if k == 0 {
            return Vec::new();
        }
        let mut best: Vec<(f64, usize)> = Vec::with_capacity(k + 1);
        self.search(0, &q, k, &mut best);
        best.into_iter().map(|(d, i)| (i, d)).collect()
    }

    fn search(&self, node: usize, q: &[f64; 3], k: usize, best: &mut Vec<(f64, usize)>) {
        match self.nodes[node] {
            Node::Leaf { start, end } => {
                for i in start..end {
                    let cand = (sq_dist(q, &self.points[i]), self.index[i]);
                    if best.len() == k && !less(cand, best[k - 1]) {
                        continue;
                    }
                    let pos = best.partition_point(|&b| less(b, cand));
                    best.insert(pos, cand);
                    best.truncate(k);
                }
            }
            Node::Inner {
                axis,
                split,
                left,
                right,
            } => {
                let diff = q[axis] - split;
                let (near, far) = if diff < 0.0 {
                    (left, right)
                } else {
                    (right, left)
                };
                self.search(near, q, k, best);
                // Rounding is monotone, so diff^2 never exceeds the computed squared distance of
                // any point beyond the plane: the bound is exact in floating point too.
                if best.len() < k || diff * diff <= best[k - 1].0 {
                    self.search(far, q, k, best);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute(points: &[[f64; 3]], q: [f64; 3], k: usize) -> Vec<(usize, f64)> {
        let mut all: Vec<(f64, usize)> = points
            .iter()
            .enumerate()
            .map(|(i, p)| (sq_dist(&q, p), i))
            .collect();
        all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        all.truncate(k);
        all.into_iter().map(|(d, i)| (i, d)).collect()
    }

    #[test]
    fn empty_and_tiny() {
        let t = KdTree::build(&[]);
        assert!(t.is_empty());
        assert_eq!(t.nearest([0.0; 3]), None);
        assert!(t.knn([0.0; 3], 5).is_empty());
        let t = KdTree::build(&[[1.0, 2.0, 3.0]]);
        assert_eq!(t.nearest([1.0, 2.0, 4.0]), Some((0, 1.0)));
        assert_eq!(t.knn([1.0, 2.0, 4.0], 0), vec![]);
    }

    proptest::proptest! {
        #[test]
        fn matches_brute_force(
            // Coordinates on a coarse grid so that duplicates and distance ties are common.
            pts in proptest::collection::vec(proptest::array::uniform3(-6i32..6), 1..200),
            qs in proptest::collection::vec(proptest::array::uniform3(-70i32..70), 1..10),
            k in 1usize..40,
            dup in 0usize..4,
        ) {
            let mut points: Vec<[f64; 3]> = pts.iter().map(|p| p.map(|x| f64::from(x) * 0.5)).collect();
            for d in 0..dup.min(points.len()) {
                points.push(points[d]);
            }
            let tree = KdTree::build(&points);
            for q in qs {
                let q = q.map(|x| f64::from(x) * 0.05);
                let want = brute(&points, q, k);
                proptest::prop_assert_eq!(tree.knn(q, k), want.clone());
                proptest::prop_assert_eq!(tree.nearest(q), want.first().copied());
            }
        }

        #[test]
        fn matches_brute_force_continuous(
            pts in proptest::collection::vec(proptest::array::uniform3(-1e3f64..1e3), 1..300),
            q in proptest::array::uniform3(-1.2e3f64..1.2e3),
            k in 1usize..50,
        ) {
            let tree = KdTree::build(&pts);
            proptest::prop_assert_eq!(tree.knn(q, k), brute(&pts, q, k));
        }
    }

    #[test]
    fn all_duplicates_and_k_above_n() {
        let points = vec![[0.5, 0.5, 0.5]; 50];
        let tree = KdTree::build(&points);
        let got = tree.knn([0.0; 3], 80);
        assert_eq!(got.len(), 50);
        assert!(got
            .iter()
            .enumerate()
            .all(|(j, &(i, d))| i == j && d == 0.75));
    }
}
