//! Maximum clique of the consistency graph, searched among high-core vertices.
//!
//! Why a clique and not just the max k-core: with random wrong matches the max k-core is
//! mostly outliers once they exceed ~90% (every outlier has ~p*N random edges, so the outliers
//! alone form a core as deep as the inliers' one), and GNC-TLS then has to reject >95% of its
//! measurements, where it breaks down. The true matches form a clique, while cliques among
//! random edges stay tiny (~2 log N / log(1/p)). A greedy pass finds the inlier clique in a
//! few hundred microseconds; a bounded exact search (bitset branch and bound with greedy
//! colouring, San Segundo's BBMC) then proves it maximum or improves it.

use super::kcore::Graph;

/// Above this many candidates the N x N bitset would pass ~32 MiB; keep the highest cores.
const MAX_CANDIDATES: usize = 16_384;
/// Greedy seeds tried, in order of decreasing (core number, degree).
const GREEDY_SEEDS: usize = 32;
/// Work budget of the exact search in 64-bit word operations (~10 ms on one core). When it
/// runs out the best clique found so far is returned and `exact` is false.
const WORK_BUDGET: u64 = 40_000_000;

pub(crate) struct Clique {
    /// Member vertices, sorted ascending.
    pub members: Vec<u32>,
    /// True when the exact search finished, so `members` is a maximum clique.
    pub exact: bool,
    /// Vertices the search ran over (core number >= 2, capped).
    pub candidates: usize,
    /// Size the greedy pass reached before the exact search.
    pub greedy_size: usize,
}

/// Adjacency rows over a subset of the vertices, one bitset each, in the subset's order.
pub(crate) struct Bits {
    pub(crate) words: usize,
    rows: Vec<u64>,
}

impl Bits {
    /// The subgraph of `g` induced on `verts`: local vertex k is `verts[k]`.
    pub(crate) fn induced(g: &Graph, verts: &[u32]) -> Bits {
        let m = verts.len();
        let mut local = vec![u32::MAX; g.len()];
        for (k, &v) in verts.iter().enumerate() {
            local[v as usize] = k as u32;
        }
        let words = m.div_ceil(64).max(1);
        let mut rows = vec![0u64; m * words];
        for (k, &v) in verts.iter().enumerate() {
            for &u in g.neighbors(v as usize) {
                let l = local[u as usize];
                if l != u32::MAX {
                    rows[k * words + l as usize / 64] |= 1 << (l % 64);
                }
            }
        }
        Bits { words, rows }
    }

    pub(crate) fn row(&self, v: usize) -> &[u64] {
        &self.rows[v * self.words..(v + 1) * self.words]
    }
}

fn count(b: &[u64]) -> usize {
    b.iter().map(|w| w.count_ones() as usize).sum()
}

/// Indices of the set bits, ascending.
pub(crate) fn ones(b: &[u64]) -> impl Iterator<Item = usize> + '_ {
    b.iter().enumerate().flat_map(|(k, &w)| {
        let mut w = w;
        std::iter::from_fn(move || {
            (w != 0).then(|| {
                let b = w.trailing_zeros() as usize;
                w &= w - 1;
                k * 64 + b
            })
        })
    })
}

/// Search a maximum clique among vertices with core number >= 2 (a clique of 3 needs it).
pub(crate) fn max_clique(g: &Graph, core: &[u32]) -> Clique {
    // Local order: decreasing core, then degree. Two reasons: vertices that may join a clique
    // larger than L (core >= L) form a prefix, and colouring in this order gives tight bounds.
    let mut cand: Vec<u32> = (0..g.len() as u32).filter(|&v| core[v as usize] >= 2).collect();
    cand.sort_by_key(|&v| (std::cmp::Reverse(core[v as usize]), std::cmp::Reverse(g.degree(v as usize)), v));
    let capped = cand.len() > MAX_CANDIDATES;
    cand.truncate(MAX_CANDIDATES);
    let m = cand.len();
    if m == 0 {
        return Clique { members: Vec::new(), exact: true, candidates: 0, greedy_size: 0 };
    }
    let bits = Bits::induced(g, &cand);
    let lcore: Vec<u32> = cand.iter().map(|&v| core[v as usize]).collect();
    // prefix(s) = number of local vertices with core >= s.
    let prefix = |s: usize| lcore.partition_point(|&c| c as usize >= s);

    let mut best = greedy(&bits, &lcore, &prefix);
    let greedy_size = best.len();
    // A clique of size q lies in the (q-1)-core, so max core + 1 bounds it from above.
    let exact = if best.len() > lcore[0] as usize {
        !capped
    } else {
        let mut s = Search { bits: &bits, best: &mut best, work: 0 };
        let finished = s.run(prefix(greedy_size.max(1)));
        finished && !capped
    };
    let mut members: Vec<u32> = best.iter().map(|&l| cand[l as usize]).collect();
    members.sort_unstable();
    Clique { members, exact, candidates: m, greedy_size }
}

/// Greedy clique from a few high-core seeds: keep the seed's neighbours that could still join
/// a clique larger than the best one, order them by how many of each other they see, and add
/// each one still adjacent to everything chosen so far.
fn greedy(bits: &Bits, lcore: &[u32], prefix: &dyn Fn(usize) -> usize) -> Vec<u32> {
    let w = bits.words;
    let mut best: Vec<u32> = Vec::new();
    let mut p = vec![0u64; w];
    for (s, &cs) in lcore.iter().enumerate().take(GREEDY_SEEDS) {
        if (cs as usize) < best.len() {
            break; // no later seed (lower core) can lead to a larger clique
        }
        let lim = prefix(best.len().max(1));
        p.copy_from_slice(bits.row(s));
        clear_from(&mut p, lim);
        let mut order: Vec<(usize, usize)> = ones(&p)
            .map(|u| (bits.row(u).iter().zip(&p).map(|(a, b)| (a & b).count_ones() as usize).sum(), u))
            .collect();
        order.sort_unstable_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
        let mut clique = vec![s as u32];
        for &(_, u) in &order {
            if p[u / 64] >> (u % 64) & 1 == 1 {
                clique.push(u as u32);
                for (x, y) in p.iter_mut().zip(bits.row(u)) {
                    *x &= y;
                }
            }
        }
        if clique.len() > best.len() {
            best = clique;
        }
    }
    best
}

/// Clear every bit at index >= `lim`.
fn clear_from(b: &mut [u64], lim: usize) {
    let (k, r) = (lim / 64, lim % 64);
    if k < b.len() {
        b[k] &= (1u64 << r) - 1;
        b[k + 1..].iter_mut().for_each(|x| *x = 0);
    }
}

struct Search<'a> {
    bits: &'a Bits,
    best: &'a mut Vec<u32>,
    work: u64,
}

/// One level of the branch and bound: the candidate set and its colour-sorted vertices.
struct Frame {
    p: Vec<u64>,
    order: Vec<u32>,
    colors: Vec<u32>,
    next: usize,
}

enum Step {
    Pruned,
    Recorded,
    Branch(Frame),
}

impl Search<'_> {
    /// Iterative BBMC over the first `lim` local vertices (an explicit stack: cliques of
    /// thousands would otherwise recurse thousands of frames deep). Returns false when the
    /// work budget ran out.
    fn run(&mut self, lim: usize) -> bool {
        let mut p0 = vec![u64::MAX; self.bits.words];
        clear_from(&mut p0, lim);
        let mut c: Vec<u32> = Vec::new();
        let mut stack = match self.step(&c, p0) {
            Step::Branch(f) => vec![f],
            _ => return true,
        };
        while let Some(top) = stack.last_mut() {
            if top.next == 0 {
                stack.pop();
                c.pop();
                continue;
            }
            top.next -= 1;
            let k = top.next;
            // Colours are non-decreasing along `order`: once this vertex cannot beat the best
            // clique, neither can any vertex before it.
            if c.len() + top.colors[k] as usize <= self.best.len() {
                top.next = 0;
                continue;
            }
            let v = top.order[k] as usize;
            let np: Vec<u64> = top.p.iter().zip(self.bits.row(v)).map(|(a, b)| a & b).collect();
            top.p[v / 64] &= !(1u64 << (v % 64));
            c.push(v as u32);
            match self.step(&c, np) {
                Step::Branch(f) => stack.push(f),
                _ => {
                    c.pop();
                }
            }
            if self.work > WORK_BUDGET {
                return false;
            }
        }
        true
    }

    /// Colour `p` greedily (each colour class an independent set, so a clique uses each colour
    /// at most once and |c| + colour bounds any extension) and decide what to do with it.
    fn step(&mut self, c: &[u32], p: Vec<u64>) -> Step {
        let n = count(&p);
        if c.len() + n <= self.best.len() {
            return Step::Pruned;
        }
        if n == 0 {
            *self.best = c.to_vec();
            return Step::Recorded;
        }
        let words = self.bits.words;
        // Only colours >= kmin can lead past the best clique; lower ones are never branched on.
        let kmin = (self.best.len() + 1).saturating_sub(c.len()).max(1);
        let mut u = p.clone();
        let mut q = vec![0u64; words];
        let (mut order, mut colors) = (Vec::new(), Vec::new());
        let mut color = 0u32;
        let mut first = 0; // words of `u` before this index are empty
        while first < words {
            if u[first] == 0 {
                first += 1;
                continue;
            }
            color += 1;
            q[first..].copy_from_slice(&u[first..]);
            let mut w = first;
            while w < words {
                if q[w] == 0 {
                    w += 1;
                    continue;
                }
                let v = w * 64 + q[w].trailing_zeros() as usize;
                q[w] &= q[w] - 1;
                u[w] &= !(1u64 << (v % 64));
                // Neighbours of v cannot share its colour.
                for (x, y) in q[w..].iter_mut().zip(&self.bits.row(v)[w..]) {
                    *x &= !y;
                }
                self.work += (words - w) as u64;
                if color as usize >= kmin {
                    order.push(v as u32);
                    colors.push(color);
                }
            }
        }
        if color as usize == n {
            // Every vertex got its own colour only if p is itself a clique: take it whole.
            if c.len() + n > self.best.len() {
                *self.best = c.iter().copied().chain(ones(&p).map(|v| v as u32)).collect();
                return Step::Recorded;
            }
            return Step::Pruned;
        }
        if order.is_empty() {
            return Step::Pruned;
        }
        let next = order.len();
        Step::Branch(Frame { p, order, colors, next })
    }
}

#[cfg(test)]
mod tests {
    use super::super::kcore::{Graph, core_numbers};
    use super::*;
    use crate::register::robust::kabsch::V3;

    /// Brute force over all subsets (n <= 16).
    fn brute(g: &Graph) -> usize {
        let n = g.len();
        let adj = |a: usize, b: usize| g.neighbors(a).contains(&(b as u32));
        (0u32..1 << n)
            .filter(|&s| (0..n).all(|a| (a + 1..n).all(|b| s >> a & 1 == 0 || s >> b & 1 == 0 || adj(a, b))))
            .map(|s| s.count_ones() as usize)
            .max()
            .unwrap()
    }

    #[test]
    fn finds_maximum_cliques_of_small_random_graphs() {
        // Random points with a loose bound give random-looking consistency graphs.
        let mut x = 99u64;
        let mut rnd = || {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (x >> 11) as f64 / (1u64 << 53) as f64
        };
        for _ in 0..30 {
            let s: Vec<V3> = (0..16).map(|_| V3::new(rnd(), rnd(), rnd())).collect();
            let t: Vec<V3> = (0..16).map(|_| V3::new(rnd(), rnd(), rnd())).collect();
            let g = Graph::build(&s, &t, 0.25);
            let core = core_numbers(&g);
            let c = max_clique(&g, &core);
            let want = brute(&g);
            if want >= 3 {
                assert_eq!(c.members.len(), want);
                assert!(c.exact);
                for (k, &a) in c.members.iter().enumerate() {
                    for &b in &c.members[k + 1..] {
                        assert!(g.neighbors(a as usize).contains(&b));
                    }
                }
            }
        }
    }
}
