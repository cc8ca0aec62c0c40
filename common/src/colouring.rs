//! The conflict graph of a level and its colouring into frames.
//!
//! Vertices are projector blocks; two blocks conflict when some camera pixel (of
//! any camera) may receive light from both. Conflicts arrive as cliques (one per
//! distinct candidate set), never as pair lists. A colour is a frame: blocks of one
//! colour are lit together. The number of colours is the number of frames the
//! level costs, so the heuristic matters. Pure and deterministic: equal inputs
//! give equal frames.

use serde::{Deserialize, Serialize};
use std::collections::HashSet;

/// How a level's conflict graph is coloured.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Colouring {
    /// First fit in block order: the paper's plain greedy colouring.
    Greedy,
    /// DSATUR (Brelaz 1979): always colour the vertex with the most distinct
    /// neighbour colours next. Optimal on the unions of cliques that typical
    /// levels produce, and never worse than greedy by much elsewhere. Where
    /// it takes more colours than the largest clique, a bounded tabu search
    /// then tries to take colours off (`ConflictGraph::tabu`).
    #[default]
    Dsatur,
}

/// A conflict graph given as cliques over vertices `0..n`: two vertices are
/// adjacent when some clique holds both. Stored as cliques and per-vertex
/// memberships (memory linear in the clique sizes, never in the pairs).
#[derive(Clone, Debug, Default)]
pub struct ConflictGraph {
    n: usize,
    clique_offsets: Vec<u32>,
    clique_members: Vec<u32>,
    member_offsets: Vec<u32>,
    memberships: Vec<u32>,
    /// Groups of vertices that every clique holds whole ([`Self::with_groups`]).
    groups: Option<Groups>,
    /// DSATUR walks the cliques even where bitset rows would pay (tests of
    /// the walks).
    walk_only: bool,
}

/// Vertex groups, and each clique as a run of groups.
#[derive(Clone, Debug, Default)]
struct Groups {
    /// Each group's members, in the order every clique holds them.
    offsets: Vec<u32>,
    members: Vec<u32>,
    /// Each clique's groups, in its order.
    clique_offsets: Vec<u32>,
    clique_groups: Vec<u32>,
}

impl Groups {
    fn of_clique(&self, c: u32) -> &[u32] {
        &self.clique_groups
            [self.clique_offsets[c as usize] as usize..self.clique_offsets[c as usize + 1] as usize]
    }

    fn members(&self, g: u32) -> &[u32] {
        &self.members[self.offsets[g as usize] as usize..self.offsets[g as usize + 1] as usize]
    }
}

impl ConflictGraph {
    /// Builds the graph on `n` vertices from cliques (duplicates are harmless).
    pub fn from_cliques<'a>(n: usize, cliques: impl Iterator<Item = &'a [u32]>) -> Self {
        let mut clique_offsets = vec![0u32];
        let mut clique_members = Vec::new();
        for c in cliques {
            if c.len() < 2 {
                continue;
            }
            clique_members.extend_from_slice(c);
            clique_offsets.push(clique_members.len() as u32);
        }
        let mut member_offsets = vec![0u32; n + 1];
        for &v in &clique_members {
            member_offsets[v as usize + 1] += 1;
        }
        for i in 0..n {
            member_offsets[i + 1] += member_offsets[i];
        }
        let mut fill = member_offsets.clone();
        let mut memberships = vec![0u32; clique_members.len()];
        for c in 0..clique_offsets.len() - 1 {
            for &v in &clique_members[clique_offsets[c] as usize..clique_offsets[c + 1] as usize] {
                memberships[fill[v as usize] as usize] = c as u32;
                fill[v as usize] += 1;
            }
        }
        ConflictGraph {
            n,
            clique_offsets,
            clique_members,
            member_offsets,
            memberships,
            groups: None,
            walk_only: false,
        }
    }

    /// Declares groups of vertices (disjoint) that every clique holds whole,
    /// each as one run in the group's order, as a level's cliques hold each
    /// parent block's children ([`crate::acquisition::adaptive`]). DSATUR's
    /// walk over a vertex's cliques then passes a group met before in one
    /// step instead of member by member. Its first visits, and so the
    /// colouring, are the same: a vertex is first met with its group. (On
    /// the orchestration bench's level of 3066 blocks, 5.0M member visits,
    /// 4.3M of them to neighbours met before, become group visits, about a
    /// third as many at its 3 children a parent: an estimate; the planning
    /// time measured is at `adaptive::GROUPED_WALK_OVERLAP`.) A graph some
    /// clique of which holds part of a group, or a group out of order, is
    /// returned as it is.
    pub fn with_groups<'a>(mut self, groups: impl Iterator<Item = &'a [u32]>) -> Self {
        let n = self.n;
        let mut group_of = vec![u32::MAX; n];
        let (mut offsets, mut members) = (vec![0u32], Vec::with_capacity(n));
        for g in groups {
            let id = offsets.len() as u32 - 1;
            for &v in g {
                match group_of.get_mut(v as usize) {
                    Some(slot) if *slot == u32::MAX => *slot = id,
                    _ => return self,
                }
            }
            members.extend_from_slice(g);
            offsets.push(members.len() as u32);
        }
        // A vertex of no group is a group of its own.
        for (v, slot) in group_of.iter_mut().enumerate() {
            if *slot == u32::MAX {
                *slot = offsets.len() as u32 - 1;
                members.push(v as u32);
                offsets.push(members.len() as u32);
            }
        }
        let mut clique_offsets = Vec::with_capacity(self.clique_offsets.len());
        clique_offsets.push(0u32);
        let mut clique_groups = Vec::new();
        for c in 0..self.clique_count() {
            let clique = self.clique(c as u32);
            let mut i = 0;
            while i < clique.len() {
                let g = group_of[clique[i] as usize] as usize;
                let whole = &members[offsets[g] as usize..offsets[g + 1] as usize];
                if clique.get(i..i + whole.len()) != Some(whole) {
                    return self;
                }
                clique_groups.push(g as u32);
                i += whole.len();
            }
            clique_offsets.push(clique_groups.len() as u32);
        }
        self.groups = Some(Groups {
            offsets,
            members,
            clique_offsets,
            clique_groups,
        });
        self
    }

    pub fn vertex_count(&self) -> usize {
        self.n
    }

    pub fn clique_count(&self) -> usize {
        self.clique_offsets.len() - 1
    }

    fn clique(&self, c: u32) -> &[u32] {
        &self.clique_members
            [self.clique_offsets[c as usize] as usize..self.clique_offsets[c as usize + 1] as usize]
    }

    /// Calls `f` for every neighbour of `v` (a neighbour in several cliques is
    /// visited once per clique).
    pub fn for_each_neighbour(&self, v: usize, mut f: impl FnMut(u32)) {
        for &c in
            &self.memberships[self.member_offsets[v] as usize..self.member_offsets[v + 1] as usize]
        {
            for &u in self.clique(c) {
                if u as usize != v {
                    f(u);
                }
            }
        }
    }

    /// [`Self::walk`] member by member.
    #[inline]
    fn distinct_by_member(&self, v: usize, met: &mut [u32], mut f: impl FnMut(u32)) {
        self.for_each_neighbour(v, |u| {
            if met[u as usize] != v as u32 {
                met[u as usize] = v as u32;
                f(u);
            }
        });
    }

    /// [`Self::walk`] group by group (`met` by group).
    #[inline]
    fn distinct_by_group(
        &self,
        groups: &Groups,
        v: usize,
        met: &mut [u32],
        mut f: impl FnMut(u32),
    ) {
        for &c in
            &self.memberships[self.member_offsets[v] as usize..self.member_offsets[v + 1] as usize]
        {
            for &g in groups.of_clique(c) {
                if met[g as usize] != v as u32 {
                    met[g as usize] = v as u32;
                    for &u in groups.members(g) {
                        if u as usize != v {
                            f(u);
                        }
                    }
                }
            }
        }
    }

    /// Every vertex's distinct neighbours with the number of cliques it shares
    /// with each, in the order of [`Self::for_each_neighbour`]'s first visits.
    fn shared_cliques(&self) -> SharedCliques {
        let n = self.vertex_count();
        let mut met = vec![u32::MAX; n];
        let mut slot = vec![0u32; n];
        let mut offsets = Vec::with_capacity(n + 1);
        offsets.push(0u32);
        let mut list: Vec<(u32, u32)> = Vec::new();
        for v in 0..n {
            let from = list.len();
            self.for_each_neighbour(v, |u| {
                let u = u as usize;
                if met[u] != v as u32 {
                    met[u] = v as u32;
                    slot[u] = (list.len() - from) as u32;
                    list.push((u as u32, 1));
                } else {
                    list[from + slot[u] as usize].1 += 1;
                }
            });
            offsets.push(list.len() as u32);
        }
        SharedCliques { offsets, list }
    }

    /// Calls `f(u, shared)` for every neighbour `u` of `v` (`shared`: the
    /// cliques they share), from `lists` where given, else from the cliques
    /// (`shared` 1, a neighbour once per clique); the first visits' order
    /// either way.
    #[inline]
    fn for_each_shared(
        &self,
        lists: Option<&SharedCliques>,
        v: usize,
        mut f: impl FnMut(u32, u32),
    ) {
        match lists {
            Some(l) => l.of(v).iter().for_each(|&(u, w)| f(u, w)),
            None => self.for_each_neighbour(v, |u| f(u, 1)),
        }
    }

    /// Sum over `v`'s cliques of their other members: an upper bound on its degree.
    fn degree_bound(&self, v: usize) -> u32 {
        self.memberships[self.member_offsets[v] as usize..self.member_offsets[v + 1] as usize]
            .iter()
            .map(|&c| self.clique(c).len() as u32 - 1)
            .sum()
    }

    /// Colours the graph: `colour[v]` for every vertex, colours `0..count`.
    pub fn colour(&self, how: Colouring) -> (Vec<u32>, u32) {
        self.colour_with_dense(&[], how)
    }

    /// Colours the graph where the vertices of `dense` also form one clique that is
    /// not in the adjacency (a clique too large to list as pairs): they get colours
    /// `0..dense.len()` first, the rest is coloured around them.
    pub fn colour_with_dense(&self, dense: &[u32], how: Colouring) -> (Vec<u32>, u32) {
        self.colour_within(dense, how, TABU_WORK_BUDGET)
    }

    /// `colour_with_dense` with the tabu search's budget (`TABU_WORK_BUDGET`
    /// by default; 0: DSATUR alone).
    pub fn colour_within(&self, dense: &[u32], how: Colouring, search: u64) -> (Vec<u32>, u32) {
        let mut colour = vec![u32::MAX; self.vertex_count()];
        for (c, &v) in dense.iter().enumerate() {
            colour[v as usize] = c as u32;
        }
        match how {
            Colouring::Greedy => self.greedy(colour, dense.len() as u32),
            Colouring::Dsatur => {
                // The rows, where they pay, serve DSATUR and the search's bound.
                let rows = self.rows();
                let (mut colour, mut count) = self.dsatur_with(colour, dense, rows.as_ref());
                if dense.is_empty() {
                    self.tabu(&mut colour, &mut count, search, rows.as_ref());
                }
                (colour, count)
            }
        }
    }

    /// The largest clique's size: no colouring takes fewer colours.
    pub fn largest_clique(&self) -> u32 {
        self.clique_offsets
            .windows(2)
            .map(|w| w[1] - w[0])
            .max()
            .unwrap_or(0)
    }

    /// Bitset rows of the graph where they pay (`Rows::paying`), unless a
    /// test pins the walk.
    fn rows(&self) -> Option<Rows> {
        Rows::paying(self).filter(|_| !self.walk_only)
    }

    /// A clique of the graph itself, not only a listed one, grown greedily
    /// from a proper colouring: from a vertex of the highest colour, each
    /// next member the vertex of highest colour (then largest degree bound)
    /// adjacent to all before it, one start after another in that order,
    /// within `budget` neighbour visits. A DSATUR colouring puts a vertex of
    /// each lower colour beside every vertex of its highest, which makes
    /// the first start's clique a large one (on the orchestration bench's
    /// levels of 256 and 3066 blocks, 32 and 116, both the largest there is
    /// (checked exhaustively), against listed cliques of 28 and 112). Its
    /// members (their count a lower bound on the colours) and the work spent.
    /// On bitset rows where they pay ([`Self::grown_on_rows`]).
    pub fn grown_clique(&self, colour: &[u32], budget: u64) -> (Vec<u32>, u64) {
        self.grown_clique_with(colour, budget, self.rows().as_ref())
    }

    /// [`Self::grown_clique`] on `rows` when given (the colouring's own).
    fn grown_clique_with(
        &self,
        colour: &[u32],
        budget: u64,
        rows: Option<&Rows>,
    ) -> (Vec<u32>, u64) {
        let n = self.vertex_count();
        let degree: Vec<u32> = (0..n).map(|v| self.degree_bound(v)).collect();
        let order = |v: u32| {
            (
                std::cmp::Reverse(colour[v as usize]),
                std::cmp::Reverse(degree[v as usize]),
                v,
            )
        };
        let mut starts: Vec<u32> = (0..n as u32).collect();
        starts.sort_unstable_by_key(|&v| order(v));
        // No clique outgrows a proper colouring's colours.
        let colours = colour.iter().max().map_or(0, |&c| c + 1);
        if let Some(rows) = rows {
            return self.grown_on_rows(rows, &starts, colours, &order, budget);
        }
        // mark[u] == stamp: u is adjacent to every member so far.
        let mut mark = vec![0u32; n];
        let mut stamp = 0u32;
        let (mut best, mut members, mut spent) = (Vec::new(), Vec::new(), 0u64);
        let mut cand: Vec<u32> = Vec::new();
        for &s in &starts {
            if spent >= budget || best.len() as u32 >= colours {
                break;
            }
            // (A clique through `s` has at most its degree bound + 1 members.)
            if (degree[s as usize] as usize) < best.len() {
                continue;
            }
            stamp += 1;
            cand.clear();
            self.for_each_neighbour(s as usize, |u| {
                if mark[u as usize] != stamp {
                    mark[u as usize] = stamp;
                    cand.push(u);
                }
            });
            spent += degree[s as usize] as u64;
            cand.sort_unstable_by_key(|&u| order(u));
            // Members join in `cand`'s order: a candidate still marked is
            // adjacent to every member, and each join narrows the marks to
            // its own neighbours.
            members.clear();
            members.push(s);
            for &u in &cand {
                if mark[u as usize] != stamp {
                    continue;
                }
                members.push(u);
                let u = u as usize;
                stamp += 1;
                self.for_each_neighbour(u, |w| {
                    if mark[w as usize] == stamp - 1 {
                        mark[w as usize] = stamp;
                    }
                });
                spent += degree[u] as u64;
            }
            if members.len() > best.len() {
                std::mem::swap(&mut best, &mut members);
            }
        }
        (best, spent)
    }

    /// [`Self::grown_clique`] on bitset rows: the same members from each
    /// start, the candidates left after each join one AND of rows (a word
    /// per 64 vertices, where the walk visits each member's cliques), and a
    /// start given up once what is left cannot outgrow the best; the rows'
    /// building counted as work (`Rows::built`, as when DSATUR built them
    /// for this). So the budget reaches more starts. The first start is
    /// always grown.
    fn grown_on_rows<K: Ord>(
        &self,
        rows: &Rows,
        starts: &[u32],
        colours: u32,
        order: &impl Fn(u32) -> K,
        budget: u64,
    ) -> (Vec<u32>, u64) {
        let words = rows.words;
        let mut spent = rows.built;
        let (mut best, mut members) = (Vec::new(), Vec::new());
        let mut cand = vec![0u64; words];
        for &s in starts {
            if (spent >= budget && !best.is_empty()) || best.len() as u32 >= colours {
                break;
            }
            let (lo, row) = rows.row(s as usize);
            cand.fill(0);
            cand[lo..lo + row.len()].copy_from_slice(row);
            spent += words as u64;
            members.clear();
            members.push(s);
            loop {
                // The best-ordered candidate left, and how many are left.
                let (mut pick, mut left) = (None::<u32>, 0usize);
                for (i, &w) in cand.iter().enumerate() {
                    let mut w = w;
                    while w != 0 {
                        let u = (i * 64) as u32 + w.trailing_zeros();
                        if pick.is_none_or(|p| order(u) < order(p)) {
                            pick = Some(u);
                        }
                        left += 1;
                        w &= w - 1;
                    }
                }
                spent += (words + left) as u64;
                let Some(u) = pick else { break };
                if members.len() + left <= best.len() {
                    break;
                }
                members.push(u);
                let (lo, row) = rows.row(u as usize);
                cand[..lo].fill(0);
                for (c, r) in cand[lo..lo + row.len()].iter_mut().zip(row) {
                    *c &= r;
                }
                cand[lo + row.len()..].fill(0);
                spent += words as u64;
            }
            if members.len() > best.len() {
                std::mem::swap(&mut best, &mut members);
            }
        }
        (best, spent)
    }

    /// Takes frames off a colouring by tabu search (TabuCol: Hertz and de
    /// Werra 1987; Galinier and Hao 1999): drop one colour (its class's
    /// vertices move to their least conflicting others), then move one
    /// conflicting vertex at a time to the colour that removes the most
    /// conflicts, a move's undoing forbidden for a while so that the search
    /// leaves local minima, until no edge joins two vertices of one colour;
    /// then drop the next. Runs while the count is above the largest clique,
    /// listed or grown (`grown_clique`, given an eighth of `budget` besides;
    /// where DSATUR meets that bound, as on most levels, the search costs
    /// nothing), within `budget` (neighbour visits and move evaluations), on
    /// levels whose table of neighbour colours (vertices x colours) fits
    /// `MAX_TABLE`, and for as long as the budget left pays for that table.
    /// A fixed seed: equal inputs still give equal frames.
    fn tabu(&self, colour: &mut Vec<u32>, count: &mut u32, budget: u64, rows: Option<&Rows>) {
        const MAX_TABLE: usize = 1 << 22;
        let started = std::time::Instant::now();
        let n = self.vertex_count();
        let listed = self.largest_clique().max(1);
        let mut lower = listed;
        let (mut spent, mut clique_work, mut table_work) = (0u64, 0u64, 0u64);
        // (A level over the table's bound is not searched: no clique either.
        // Otherwise the loop below runs on the same conditions, so what is
        // computed here is computed only where it may.)
        if *count > lower && n * (*count as usize) <= MAX_TABLE {
            // A drop's table of neighbour colours visits every vertex's cliques
            // first: with less budget left than that, not one move would follow.
            table_work = (0..self.clique_count() as u32)
                .map(|c| {
                    let s = self.clique(c).len() as u64;
                    s * (s - 1)
                })
                .sum();
            // The listed cliques' union can hold a larger clique (a level whose
            // blocks all conflict, each pair through some camera, is complete):
            // one found here ends searches that cannot succeed. (An eighth of
            // the budget on top of it: the search keeps its whole budget.)
            // Not grown where no move could follow (it took 5.7 ms of the
            // orchestration bench's level of 3066 blocks, whose table alone
            // is past the budget).
            if table_work < budget {
                let (grown, used) = self.grown_clique_with(colour, budget / 8, rows);
                lower = lower.max(grown.len() as u32);
                clique_work = used;
            }
        }
        let mut rng = crate::sim::rng::Rng::new(0x07ab_0c01);
        let from = *count;
        let searched = |count: u32, spent: u64| {
            count > lower && n * (count as usize) <= MAX_TABLE && spent + table_work < budget
        };
        // A move updates its vertex's neighbours once per shared clique: on
        // lists of distinct neighbours with their shared cliques' count, once
        // each, in the same order and with the same work counted, so the
        // search makes the same moves in less time (the orchestration
        // bench's level of 1024 blocks: 1.19M visits a walk of the cliques,
        // 115k distinct pairs). Built once for the drops, where they fit.
        let lists = (searched(*count, spent) && table_work <= MAX_SHARED_PAIRS)
            .then(|| self.shared_cliques());
        while searched(*count, spent) {
            let (fewer, used) =
                self.tabu_drop(colour, *count, budget - spent, lists.as_ref(), &mut rng);
            spent += used;
            match fewer {
                Some(fewer) => {
                    *colour = fewer;
                    *count -= 1;
                }
                None => break,
            }
        }
        if from > lower {
            tracing::debug!(
                vertices = n,
                dsatur = from,
                tabu = *count,
                listed_clique = listed,
                bound = lower,
                clique_work,
                work = spent,
                ms = started.elapsed().as_secs_f64() * 1e3,
                "tabu search"
            );
        }
    }

    /// One colour fewer than `count` from a proper colouring, within `budget`:
    /// the colouring and the work spent, or `None` when the budget ran out.
    fn tabu_drop(
        &self,
        colour: &[u32],
        count: u32,
        budget: u64,
        lists: Option<&SharedCliques>,
        rng: &mut crate::sim::rng::Rng,
    ) -> (Option<Vec<u32>>, u64) {
        const SAMPLE: usize = 64;
        // Moves without a new fewest conflicts before the search gives up.
        const STALL: u64 = 100_000;
        let n = self.vertex_count();
        let k = count as usize - 1;
        // Drop the smallest class: relabel it to `k`, its vertices to come.
        let mut sizes = vec![0u32; count as usize];
        for &c in colour {
            sizes[c as usize] += 1;
        }
        let drop = (0..count).min_by_key(|&c| sizes[c as usize]).unwrap();
        let mut col: Vec<u32> = colour
            .iter()
            .map(|&c| {
                if c == drop {
                    u32::MAX
                } else if c == k as u32 {
                    drop
                } else {
                    c
                }
            })
            .collect();
        // gamma[v * k + c]: v's neighbours (once per shared clique) of colour c.
        let mut gamma = vec![0u32; n * k];
        let mut spent = 0u64;
        for v in 0..n {
            let row = &mut gamma[v * k..(v + 1) * k];
            self.for_each_shared(lists, v, |u, w| {
                let c = col[u as usize];
                if c != u32::MAX {
                    row[c as usize] += w;
                }
                spent += w as u64;
            });
        }
        // The dropped class's vertices, each to its least conflicting colour.
        for v in 0..n {
            if col[v] != u32::MAX {
                continue;
            }
            let row = &gamma[v * k..(v + 1) * k];
            let c = (0..k).min_by_key(|&c| row[c]).unwrap() as u32;
            col[v] = c;
            self.for_each_shared(lists, v, |u, w| {
                gamma[u as usize * k + c as usize] += w;
                spent += w as u64;
            });
        }
        // The conflicting vertices, with their place in the list.
        let mut at = vec![u32::MAX; n];
        let mut conflicting: Vec<u32> = Vec::new();
        let mut conflicts: u64 = 0;
        for v in 0..n {
            let g = gamma[v * k + col[v] as usize];
            if g > 0 {
                at[v] = conflicting.len() as u32;
                conflicting.push(v as u32);
                conflicts += g as u64;
            }
        }
        conflicts /= 2;
        let mut tabu_until = vec![0u32; n * k];
        let mut best = conflicts;
        let mut iter = 0u64;
        let mut improved = 0u64;
        let mut touched: Vec<usize> = Vec::new();
        while conflicts > 0 {
            if spent >= budget || iter - improved > STALL {
                return (None, spent);
            }
            iter += 1;
            // The best move: a conflicting vertex to another colour, not
            // tabu unless it beats the best seen; ties at random.
            // (Among at most `SAMPLE` conflicting vertices drawn at random
            // where there are more: a level of 256k vertices can start with
            // thousands in conflict, and a move must stay cheap.)
            let mut choice: Option<(u32, u32)> = None;
            let mut best_delta = i64::MAX;
            let mut ties = 0u64;
            let sampled = conflicting.len().min(SAMPLE);
            for i in 0..sampled {
                let v = if sampled < conflicting.len() {
                    conflicting[(rng.next_u64() % conflicting.len() as u64) as usize]
                } else {
                    conflicting[i]
                } as usize;
                let row = &gamma[v * k..(v + 1) * k];
                let here = row[col[v] as usize] as i64;
                for (c, &g) in row.iter().enumerate() {
                    if c as u32 == col[v] {
                        continue;
                    }
                    let delta = g as i64 - here;
                    let allowed = tabu_until[v * k + c] as u64 <= iter
                        || (conflicts as i64 + delta) < best as i64;
                    if !allowed || delta > best_delta {
                        continue;
                    }
                    if delta < best_delta {
                        best_delta = delta;
                        ties = 0;
                    }
                    ties += 1;
                    // (Reservoir sampling: the new tie with odds 1 / ties.)
                    if ((rng.next_u64() >> 32) * ties) >> 32 == 0 {
                        choice = Some((v as u32, c as u32));
                    }
                }
            }
            spent += (sampled * k) as u64;
            let Some((v, to)) = choice else {
                // Every move tabu: let the oldest prohibitions lapse.
                continue;
            };
            let v = v as usize;
            let from = col[v];
            tabu_until[v * k + from as usize] =
                (iter + conflicting.len() as u64 * 6 / 10 + rng.next_u64() % 10) as u32;
            col[v] = to;
            conflicts = (conflicts as i64 + best_delta) as u64;
            if conflicts < best {
                best = conflicts;
                improved = iter;
            }
            let mut update = |u: usize, col: &[u32], gamma: &[u32]| {
                let in_conflict = gamma[u * k + col[u] as usize] > 0;
                if in_conflict && at[u] == u32::MAX {
                    at[u] = conflicting.len() as u32;
                    conflicting.push(u as u32);
                } else if !in_conflict && at[u] != u32::MAX {
                    let i = at[u] as usize;
                    let last = *conflicting.last().unwrap() as usize;
                    conflicting.swap_remove(i);
                    if last != u {
                        at[last] = i as u32;
                    }
                    at[u] = u32::MAX;
                }
            };
            touched.clear();
            self.for_each_shared(lists, v, |u, w| {
                let u = u as usize;
                gamma[u * k + from as usize] -= w;
                gamma[u * k + to as usize] += w;
                touched.push(u);
                spent += w as u64;
            });
            for &u in &touched {
                update(u, &col, &gamma);
            }
            update(v, &col, &gamma);
        }
        (Some(col), spent)
    }

    fn smallest_free(used: &mut Vec<u32>) -> u32 {
        used.sort_unstable();
        used.dedup();
        let mut c = 0;
        for &u in used.iter() {
            if u == c {
                c += 1;
            } else if u > c {
                break;
            }
        }
        c
    }

    fn greedy(&self, mut colour: Vec<u32>, mut count: u32) -> (Vec<u32>, u32) {
        let n = self.vertex_count();
        let mut used = Vec::new();
        for v in 0..n {
            if colour[v] != u32::MAX {
                continue;
            }
            used.clear();
            self.for_each_neighbour(v, |u| {
                if colour[u as usize] != u32::MAX {
                    used.push(colour[u as usize]);
                }
            });
            let c = Self::smallest_free(&mut used);
            colour[v] = c;
            count = count.max(c + 1);
        }
        (colour, count)
    }

    #[cfg(test)]
    fn dsatur(&self, colour: Vec<u32>, dense: &[u32]) -> (Vec<u32>, u32) {
        self.dsatur_with(colour, dense, self.rows().as_ref())
    }

    /// DSATUR on `rows` when given, else on the walk.
    fn dsatur_with(&self, colour: Vec<u32>, dense: &[u32], rows: Option<&Rows>) -> (Vec<u32>, u32) {
        // A level needs at least as many colours as its largest clique; one
        // whose largest clique is past 32 keeps two words of bits per vertex
        // (a colour past the bits costs a hash lookup: 3x the time of a level
        // of 120 colours), others one (half the memory traffic on the largest
        // levels, which colour in few).
        let largest = self.largest_clique() as usize;
        let wide = largest.max(dense.len()) > 32;
        if let Some(rows) = rows {
            let nb = RowWalk::new(rows, &colour);
            return match wide {
                true => self.dsatur_on::<2>(colour, dense, nb),
                false => self.dsatur_on::<1>(colour, dense, nb),
            };
        }
        // (The walk, by member or by group, is chosen here once: a branch in
        // the walk itself cost the planner bench's level 20-30%.)
        match (wide, self.groups.is_some()) {
            (true, true) => self.dsatur_on::<2>(colour, dense, CliqueWalk::<true>::new(self)),
            (true, false) => self.dsatur_on::<2>(colour, dense, CliqueWalk::<false>::new(self)),
            (false, true) => self.dsatur_on::<1>(colour, dense, CliqueWalk::<true>::new(self)),
            (false, false) => self.dsatur_on::<1>(colour, dense, CliqueWalk::<false>::new(self)),
        }
    }

    /// Calls `f` once for every neighbour of `v`, in the order of
    /// [`Self::for_each_neighbour`]'s first visits; `met` (one entry per
    /// vertex, none of them `v` before the call) marks those met: by group
    /// where `GROUPED` and the graph has groups, else by member.
    #[inline(always)]
    fn walk<const GROUPED: bool>(&self, v: usize, met: &mut [u32], f: impl FnMut(u32)) {
        match (GROUPED, &self.groups) {
            (true, Some(groups)) => self.distinct_by_group(groups, v, met, f),
            _ => self.distinct_by_member(v, met, f),
        }
    }

    /// DSATUR over `nb`'s neighbourhoods: the vertex with the most distinct
    /// neighbour colours next, then the largest degree (`nb`'s), then the
    /// largest vertex; last-in first-out among equal saturations.
    fn dsatur_on<const W: usize>(
        &self,
        mut colour: Vec<u32>,
        dense: &[u32],
        mut nb: impl Neighbourhoods,
    ) -> (Vec<u32>, u32) {
        let n = self.vertex_count();
        // Distinct colours seen among each vertex's neighbours: colours below 64
        // as a bitmask, the rest (large levels only) in a sorted list.
        let mut seen = SeenColours::<W>::new(n);
        for &v in dense {
            let c = colour[v as usize];
            nb.each_uncoloured(v as usize, &colour, |u| {
                seen.insert(u, c);
            });
        }
        // A bucket queue on saturation (lazy: a vertex is pushed again whenever
        // its saturation grows, stale entries are skipped). The first bucket
        // pops by degree, largest first; the others last-in first-out, which
        // keeps the colouring moving through neighbourhoods just touched.
        let first: Vec<u32> = (0..n as u32)
            .filter(|&v| colour[v as usize] == u32::MAX)
            .collect();
        let degrees: Vec<u32> = first.iter().map(|&v| nb.degree(v as usize)).collect();
        let mut buckets: Vec<Vec<u32>> = vec![by_degree(&first, &degrees)];
        for v in 0..n {
            if colour[v] == u32::MAX {
                let sat = seen.count(v) as usize;
                if sat > 0 {
                    if buckets.len() <= sat {
                        buckets.resize(sat + 1, Vec::new());
                    }
                    buckets[sat].push(v as u32);
                }
            }
        }
        let mut top = buckets.len() - 1;
        let mut count = dense.len() as u32;
        loop {
            while top > 0 && buckets[top].is_empty() {
                top -= 1;
            }
            let Some(v) = buckets[top].pop() else {
                break;
            };
            let v = v as usize;
            if colour[v] != u32::MAX || seen.count(v) as usize != top {
                continue; // stale entry
            }
            let c = seen.smallest_free(v);
            colour[v] = c;
            count = count.max(c + 1);
            nb.each_uncoloured(v, &colour, |u| {
                if seen.insert(u, c) {
                    let sat = seen.count(u) as usize;
                    if buckets.len() <= sat {
                        buckets.resize(sat + 1, Vec::new());
                    }
                    buckets[sat].push(u as u32);
                    top = top.max(sat);
                }
            });
        }
        (colour, count)
    }
}

/// How DSATUR meets the neighbours of a vertex it has just coloured.
trait Neighbourhoods {
    /// `v`'s degree, or a bound on it: the order of DSATUR's first bucket.
    fn degree(&self, v: usize) -> u32;
    /// Calls `f` once for every neighbour of `v` that `colour` leaves
    /// uncoloured (`v` was just coloured, or is one of the dense clique's).
    fn each_uncoloured(&mut self, v: usize, colour: &[u32], f: impl FnMut(usize));
}

/// The walk over a vertex's cliques (by group where `GROUPED` and the graph
/// has groups, else by member), in the cliques' order. A neighbour met again
/// through another clique changes nothing (its colour is already seen), so
/// each vertex's walk skips those it met already (`met`). Where the
/// cameras' conflict sets overlap that is most of the walk: on the
/// orchestration bench's level of 3066 blocks, 4.3M of its 5.0M visits,
/// which took DSATUR from 23-27 to 17-21 ms there.
struct CliqueWalk<'a, const GROUPED: bool> {
    graph: &'a ConflictGraph,
    met: Vec<u32>,
}

impl<'a, const GROUPED: bool> CliqueWalk<'a, GROUPED> {
    fn new(graph: &'a ConflictGraph) -> Self {
        CliqueWalk {
            graph,
            met: vec![u32::MAX; graph.vertex_count()],
        }
    }
}

impl<const GROUPED: bool> Neighbourhoods for CliqueWalk<'_, GROUPED> {
    fn degree(&self, v: usize) -> u32 {
        self.graph.degree_bound(v)
    }

    #[inline(always)]
    fn each_uncoloured(&mut self, v: usize, colour: &[u32], mut f: impl FnMut(usize)) {
        self.graph.walk::<GROUPED>(v, &mut self.met, |u| {
            if colour[u as usize] == u32::MAX {
                f(u as usize);
            }
        });
    }
}

/// Bitset rows ([`Rows`]): each neighbour once, in vertex order, with the
/// true degree (so the colourings can differ from the walk's, as ties fall).
struct RowWalk<'a> {
    rows: &'a Rows,
    /// A bit per vertex not yet coloured.
    uncoloured: Vec<u64>,
}

impl<'a> RowWalk<'a> {
    fn new(rows: &'a Rows, colour: &[u32]) -> Self {
        let mut uncoloured = vec![0u64; rows.words];
        for (v, &c) in colour.iter().enumerate() {
            if c == u32::MAX {
                uncoloured[v / 64] |= 1 << (v % 64);
            }
        }
        RowWalk { rows, uncoloured }
    }
}

impl Neighbourhoods for RowWalk<'_> {
    fn degree(&self, v: usize) -> u32 {
        self.rows.degree(v)
    }

    #[inline(always)]
    fn each_uncoloured(&mut self, v: usize, _: &[u32], mut f: impl FnMut(usize)) {
        self.uncoloured[v / 64] &= !(1 << (v % 64));
        let (lo, row) = self.rows.row(v);
        for (i, (&r, &u)) in row.iter().zip(&self.uncoloured[lo..]).enumerate() {
            let mut w = r & u;
            while w != 0 {
                f(64 * (lo + i) + w.trailing_zeros() as usize);
                w &= w - 1;
            }
        }
    }
}

/// A small graph's adjacency as one bitset row per vertex, for DSATUR
/// ([`RowWalk`]). The walk over a vertex's cliques
/// visits a neighbour once per clique they share, and where the cameras'
/// conflict sets overlap that is most of its visits (on the orchestration
/// bench's level of 3066 blocks, 5.0M visits for about 0.7M distinct
/// neighbours); a row is the union of its vertex's cliques, built a word
/// (64 vertices) at a time, and DSATUR then reads each neighbour once. Rows
/// cost `n * n / 8` bytes, so only graphs of up to [`Rows::MAX_VERTICES`]
/// get them, and only where building them costs less than the walk.
struct Rows {
    /// Words per row.
    words: usize,
    bits: Vec<u64>,
    /// Each row's first and last word that may be non-zero.
    span: Vec<(u32, u32)>,
    /// The building's work: each clique's words, once per member.
    built: u64,
}

impl Rows {
    /// At most 8 MB of rows.
    const MAX_VERTICES: usize = 8192;

    /// The rows of `g` where they pay: building them (each clique's words,
    /// once per member) costs under half the walk's visits (each clique's
    /// members, once per member), which are scattered where the words are
    /// read in order.
    fn paying(g: &ConflictGraph) -> Option<Rows> {
        let n = g.vertex_count();
        if !(2..=Self::MAX_VERTICES).contains(&n) {
            return None;
        }
        let (mut walk, mut build) = (0u64, 0u64);
        for c in 0..g.clique_count() as u32 {
            let clique = g.clique(c);
            let (lo, hi) = Self::words_of(clique);
            let s = clique.len() as u64;
            walk += s * s;
            build += s * u64::from(hi - lo + 1);
        }
        (2 * build < walk).then(|| Self::of(g))
    }

    /// The first and last word of a clique's members.
    fn words_of(clique: &[u32]) -> (u32, u32) {
        let (lo, hi) = clique
            .iter()
            .fold((u32::MAX, 0), |(lo, hi), &v| (lo.min(v), hi.max(v)));
        (lo / 64, hi / 64)
    }

    fn of(g: &ConflictGraph) -> Rows {
        let n = g.vertex_count();
        let words = n.div_ceil(64);
        let mut bits = vec![0u64; n * words];
        let mut span = vec![(u32::MAX, 0u32); n];
        let mut mask = vec![0u64; words];
        let mut built = 0u64;
        for c in 0..g.clique_count() as u32 {
            let clique = g.clique(c);
            let (lo, hi) = Self::words_of(clique);
            let (lo, hi) = (lo as usize, hi as usize);
            built += (clique.len() * (hi - lo + 1)) as u64;
            for &v in clique {
                mask[v as usize / 64] |= 1 << (v % 64);
            }
            for &v in clique {
                let row = &mut bits[v as usize * words..][lo..=hi];
                for (r, m) in row.iter_mut().zip(&mask[lo..=hi]) {
                    *r |= m;
                }
                let s = &mut span[v as usize];
                *s = (s.0.min(lo as u32), s.1.max(hi as u32));
            }
            mask[lo..=hi].fill(0);
        }
        // A vertex is not its own neighbour.
        for v in 0..n {
            bits[v * words + v / 64] &= !(1 << (v % 64));
        }
        Rows {
            words,
            bits,
            span,
            built,
        }
    }

    /// `v`'s words from its first that may be non-zero, and that word's index.
    #[inline]
    fn row(&self, v: usize) -> (usize, &[u64]) {
        let (lo, hi) = self.span[v];
        if lo > hi {
            return (0, &[]);
        }
        let row = &self.bits[v * self.words..(v + 1) * self.words];
        (lo as usize, &row[lo as usize..=hi as usize])
    }

    fn degree(&self, v: usize) -> u32 {
        self.row(v).1.iter().map(|w| w.count_ones()).sum()
    }
}

/// Distinct neighbours and the cliques shared with each
/// ([`ConflictGraph::shared_cliques`]).
struct SharedCliques {
    offsets: Vec<u32>,
    list: Vec<(u32, u32)>,
}

impl SharedCliques {
    fn of(&self, v: usize) -> &[(u32, u32)] {
        &self.list[self.offsets[v] as usize..self.offsets[v + 1] as usize]
    }
}

/// Per vertex, the set of colours among its coloured neighbours: colours
/// below `64 * W` as bits...
struct SeenColours<const W: usize> {
    low: Vec<[u64; W]>,
    /// ...the others, for the vertices that have any, in a set of their own
    /// (`slot[v]` indexes it, `u32::MAX` for none; `slot` is empty until a
    /// colour past the bits is seen)...
    slot: Vec<u32>,
    high: Vec<HighColours>,
    /// ...and how many in all, per vertex (kept as they are inserted: a
    /// count of the bits took a fifth of DSATUR's time, this build's
    /// baseline x86-64 having no popcount instruction).
    counts: Vec<u32>,
}

/// A vertex's colours from `SeenColours::LOW` on: a sorted list while it is
/// short against the colours it spans, then a bitset over them. A level of
/// thousands of colours inserts each neighbour's colour once per shared
/// clique, so a list (and, until 2026-12-19, a hash map of lists: 151 s for
/// a diffuse-box capture at 128x96 that takes 20 s when its levels need
/// fewer colours) made such a level quadratic in its colours; the bitset's
/// insert is constant, and it is never larger than the list it replaces.
enum HighColours {
    Sorted(Vec<u32>),
    /// Bit `c - LOW` for colour `c`.
    Bits(Vec<u64>),
}

impl<const W: usize> SeenColours<W> {
    const LOW: u32 = 64 * W as u32;

    fn new(n: usize) -> Self {
        SeenColours {
            low: vec![[0; W]; n],
            slot: Vec::new(),
            high: Vec::new(),
            counts: vec![0; n],
        }
    }

    /// Adds colour `c` to `v`'s set; whether it was new.
    #[inline]
    fn insert(&mut self, v: usize, c: u32) -> bool {
        if c < Self::LOW {
            let (w, bit) = ((c / 64) as usize, 1u64 << (c % 64));
            let new = self.low[v][w] & bit == 0;
            self.low[v][w] |= bit;
            self.counts[v] += new as u32;
            return new;
        }
        self.insert_high(v, c)
    }

    /// `insert` for a colour past the bits (kept out of line: most levels
    /// never get there). The slots are allocated with the first such colour.
    #[inline(never)]
    fn insert_high(&mut self, v: usize, c: u32) -> bool {
        if self.slot.is_empty() {
            self.slot = vec![u32::MAX; self.low.len()];
        }
        if self.slot[v] == u32::MAX {
            self.slot[v] = self.high.len() as u32;
            self.high.push(HighColours::Sorted(Vec::new()));
        }
        let k = c - Self::LOW;
        let new = match &mut self.high[self.slot[v] as usize] {
            HighColours::Bits(bits) => {
                let (w, bit) = ((k / 64) as usize, 1u64 << (k % 64));
                if w >= bits.len() {
                    bits.resize((w + 1).next_power_of_two(), 0);
                }
                let new = bits[w] & bit == 0;
                bits[w] |= bit;
                new
            }
            HighColours::Sorted(list) => match list.binary_search(&k) {
                Ok(_) => false,
                Err(pos) => {
                    list.insert(pos, k);
                    // The bitset up to the largest colour takes span / 8
                    // bytes against the list's 4 per colour.
                    let span = list[list.len() - 1] as usize + 1;
                    if list.len() >= 16 && 32 * list.len() >= span {
                        let mut bits = vec![0u64; span.div_ceil(64).next_power_of_two()];
                        for &u in list.iter() {
                            bits[(u / 64) as usize] |= 1 << (u % 64);
                        }
                        self.high[self.slot[v] as usize] = HighColours::Bits(bits);
                    }
                    true
                }
            },
        };
        self.counts[v] += new as u32;
        new
    }

    fn count(&self, v: usize) -> u32 {
        self.counts[v]
    }

    /// The smallest colour not in `v`'s set.
    fn smallest_free(&self, v: usize) -> u32 {
        for (i, &w) in self.low[v].iter().enumerate() {
            if w != u64::MAX {
                return 64 * i as u32 + w.trailing_ones();
            }
        }
        let Some(high) = self.slot.get(v).and_then(|&i| self.high.get(i as usize)) else {
            return Self::LOW;
        };
        let k = match high {
            HighColours::Sorted(list) => {
                let mut k = 0;
                for &u in list {
                    if u == k {
                        k += 1;
                    } else if u > k {
                        break;
                    }
                }
                k
            }
            HighColours::Bits(bits) => bits
                .iter()
                .position(|&w| w != u64::MAX)
                .map_or(64 * bits.len() as u32, |i| {
                    64 * i as u32 + bits[i].trailing_ones()
                }),
        };
        Self::LOW + k
    }
}

/// Upper bound on the work of colouring a level, in sum of squared clique sizes
/// (DSATUR visits every clique of a vertex when colouring it). Beyond it, the
/// largest cliques, those of a level that degenerates towards a brute-force scan,
/// are merged into one dense clique (see `colour_with_dense`).
pub const CLIQUE_WORK_BUDGET: u64 = 400_000_000;

/// The most pairs (summed over the cliques) for which the tabu search builds
/// its lists of distinct neighbours (at most 64 MB of them).
pub const MAX_SHARED_PAIRS: u64 = 8 << 20;

/// The most work (neighbour visits and move evaluations) the tabu search may
/// spend on a level after DSATUR: about 0.2 s on the 2-core VM of
/// docs/performance.md, spent whole only on a level where the search fails.
pub const TABU_WORK_BUDGET: u64 = 50_000_000;

/// The search's work per microsecond on that VM (50M in 0.2 s): a capture
/// gives it as much work per level as one pattern of its bracket exposes for
/// (`CaptureSettings::planner`), so that a failed search costs a rig about a
/// pattern's time, and a colour it takes off saves one.
pub const TABU_WORK_PER_US: u64 = 250;

/// Splits cliques into those kept as they are and the vertices of one dense
/// clique (the union of the largest ones), so that the sum of squared clique
/// sizes stays within `budget` where merging costs no frames: the union
/// stays within the largest clique's size, which a colouring needs in frames
/// anyway, or, where the largest clique holds half the level's vertices or
/// more (a level near a brute-force scan), within the level. A level over
/// the budget through many moderate cliques is coloured over it. (Until
/// 2026-12-17 the union had no bound: a pixel level of 4 cameras of 640x480
/// at 1024x768, 703,378 cliques of at most 112 children and 1.24e9 work,
/// merged 780,828 of its 780,846 children into one clique, a frame each; a
/// bound of 4 times the largest clique still made it 442 frames.)
/// Merging over-constrains (more frames), never under-constrains.
/// `vertices` is the level's vertex count (every clique's vertices are below it).
pub fn split_dense(
    cliques: Vec<Vec<u32>>,
    vertices: usize,
    budget: u64,
) -> (Vec<Vec<u32>>, Vec<u32>) {
    let pairs = |c: &Vec<u32>| (c.len() as u64) * (c.len() as u64);
    let mut total: u64 = cliques.iter().map(pairs).sum();
    if total <= budget {
        return (cliques, Vec::new());
    }
    let mut cliques = cliques;
    cliques.sort_by_key(|c| std::cmp::Reverse(c.len()));
    let largest = cliques[0].len();
    let most = if 2 * largest >= vertices {
        vertices
    } else {
        largest
    };
    let mut dense = Vec::new();
    let mut split = 0;
    let mut union = HashSet::new();
    while split < cliques.len() && total > budget {
        let grown = union.len()
            + cliques[split]
                .iter()
                .filter(|v| !union.contains(*v))
                .count();
        if grown > most {
            break;
        }
        union.extend(cliques[split].iter().copied());
        total -= pairs(&cliques[split]);
        dense.extend_from_slice(&cliques[split]);
        split += 1;
    }
    dense.sort_unstable();
    dense.dedup();
    (cliques.split_off(split), dense)
}

/// Checks a colouring: no edge joins two vertices of one colour.
pub fn is_proper(graph: &ConflictGraph, colour: &[u32]) -> bool {
    (0..graph.vertex_count()).all(|v| {
        let mut ok = true;
        graph.for_each_neighbour(v, |u| ok &= colour[u as usize] != colour[v]);
        ok
    })
}

/// `vertices` (increasing) by increasing degree bound `degrees[i]`, the larger
/// vertex first among equal degrees: DSATUR's first bucket, which it pops from
/// the end. Counting takes two passes; sorting the million vertices of the
/// planner bench by a cached key took a tenth of its planning. Degrees far
/// above the vertex count are sorted instead, as `(degree, Reverse(vertex))`
/// packed in a u64.
fn by_degree(vertices: &[u32], degrees: &[u32]) -> Vec<u32> {
    debug_assert!(vertices.windows(2).all(|w| w[0] < w[1]));
    let max = degrees.iter().copied().max().unwrap_or(0) as usize;
    if max > 4 * vertices.len() + 1024 {
        let mut keys: Vec<u64> = vertices
            .iter()
            .zip(degrees)
            .map(|(&v, &d)| (u64::from(d) << 32) | u64::from(u32::MAX - v))
            .collect();
        keys.sort_unstable();
        return keys.into_iter().map(|k| u32::MAX - k as u32).collect();
    }
    let mut start = vec![0usize; max + 2];
    for &d in degrees {
        start[d as usize + 1] += 1;
    }
    for d in 1..start.len() {
        start[d] += start[d - 1];
    }
    let mut out = vec![0u32; vertices.len()];
    // Larger vertices first within a degree: placed from the end of the input.
    for (&v, &d) in vertices.iter().zip(degrees).rev() {
        out[start[d as usize]] = v;
        start[d as usize] += 1;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A level's shape: groups of 1-4 vertices (a parent's children, in a
    /// shuffled vertex order), each group a clique, and cliques that are runs
    /// of whole groups (the parents a pixel wants subdivided together).
    fn grouped_level(rng: &mut crate::sim::Rng, n: usize) -> (Vec<Vec<u32>>, Vec<Vec<u32>>) {
        let mut order: Vec<u32> = (0..n as u32).collect();
        for i in (1..n).rev() {
            order.swap(i, (rng.next_u64() % (i as u64 + 1)) as usize);
        }
        let mut groups = Vec::new();
        let mut rest = &order[..];
        while !rest.is_empty() {
            let k = (1 + rng.next_u64() % 4).min(rest.len() as u64) as usize;
            groups.push(rest[..k].to_vec());
            rest = &rest[k..];
        }
        let mut cliques: Vec<Vec<u32>> = groups.clone();
        for _ in 0..n / 2 {
            let k = 2 + (rng.next_u64() % 12) as usize;
            let at = (rng.next_u64() % groups.len() as u64) as usize;
            let mut c = Vec::new();
            for j in 0..k {
                // Mostly nearby groups, as a pixel's parents are.
                let g = (at + j * (1 + (rng.next_u64() % 3) as usize)) % groups.len();
                c.extend_from_slice(&groups[g]);
            }
            cliques.push(c);
        }
        (groups, cliques)
    }

    #[test]
    fn grouped_walks_colour_exactly_as_member_walks() {
        let mut rng = crate::sim::Rng::new(11);
        for round in 0..60 {
            let n = 20 + (rng.next_u64() % 600) as usize;
            let (groups, cliques) = grouped_level(&mut rng, n);
            let mut plain = ConflictGraph::from_cliques(n, cliques.iter().map(|c| &c[..]));
            plain.walk_only = true;
            let grouped = plain.clone().with_groups(groups.iter().map(|g| &g[..]));
            assert!(grouped.groups.is_some(), "round {round}");
            // DSATUR alone, DSATUR then the tabu search, and around a dense
            // clique: the same colours, vertex by vertex.
            let dense: Vec<u32> = groups.iter().take(3).flatten().copied().collect();
            for (d, budget) in [(&[][..], 0), (&[][..], TABU_WORK_BUDGET), (&dense[..], 0)] {
                let a = plain.colour_within(d, Colouring::Dsatur, budget);
                let b = grouped.colour_within(d, Colouring::Dsatur, budget);
                assert_eq!(a, b, "round {round}, dense {}", d.len());
                assert!(is_proper(&grouped, &b.0));
            }
        }
        // A clique holding part of a group, or a group out of its order:
        // the graph keeps its member walk.
        let g = ConflictGraph::from_cliques(4, [&[0u32, 1][..], &[1, 2, 3][..]].into_iter());
        assert!(g
            .clone()
            .with_groups([&[0u32, 1][..]].into_iter())
            .groups
            .is_none());
        assert!(g
            .clone()
            .with_groups([&[1u32, 0][..]].into_iter())
            .groups
            .is_none());
        assert!(g
            .clone()
            .with_groups([&[2u32, 3][..]].into_iter())
            .groups
            .is_some());
        assert!(g.with_groups([&[2u32, 2][..]].into_iter()).groups.is_none());
    }

    /// DSATUR's first bucket, by counting (or, for degrees past the
    /// counting's limit, the packed sort), is the order of sorting by
    /// `(degree, Reverse(vertex))`: few and many distinct degrees, ties, no
    /// vertices.
    #[test]
    fn vertices_by_degree_count_as_they_sort() {
        let mut rng = crate::sim::Rng::new(5);
        for round in 0..50 {
            let n = (rng.next_u64() % 300) as usize;
            let spread = [1, 4, 50, 10_000, 1 << 30][round % 5];
            let vertices: Vec<u32> = (0..n as u32)
                .filter(|_| !rng.next_u64().is_multiple_of(3))
                .collect();
            let degrees: Vec<u32> = vertices
                .iter()
                .map(|_| (rng.next_u64() % spread) as u32)
                .collect();
            let mut want: Vec<(u32, std::cmp::Reverse<u32>)> = vertices
                .iter()
                .zip(&degrees)
                .map(|(&v, &d)| (d, std::cmp::Reverse(v)))
                .collect();
            want.sort();
            let want: Vec<u32> = want.into_iter().map(|(_, v)| v.0).collect();
            assert_eq!(by_degree(&vertices, &degrees), want, "round {round}");
        }
    }

    /// Over the budget, a level whose cliques cover most of it merges into
    /// one dense clique (a frame per vertex, as its cliques need anyway); a
    /// level of many small disjoint cliques merges no more than its largest
    /// and keeps its colour count.
    #[test]
    fn only_cliques_near_the_largest_merge_into_the_dense_one() {
        // 100 vertices, 10 cliques of 90 of them each (rotated): every pair
        // is in some clique, so the level needs 100 frames merged or not.
        let near: Vec<Vec<u32>> = (0..10u32)
            .map(|r| (0..90u32).map(|i| (i + 10 * r) % 100).collect())
            .collect();
        let (kept, dense) = split_dense(near, 100, 1000);
        assert_eq!(dense, (0..100).collect::<Vec<u32>>());
        assert!(kept.iter().map(|c| c.len().pow(2)).sum::<usize>() <= 1000 || kept.is_empty());
        // 10,000 disjoint cliques of 8 (work 640,000) and one of 12, a budget
        // of 1000: the 12 merge, no more, and the colouring takes 12 frames,
        // not one per merged vertex.
        let mut small: Vec<Vec<u32>> = (0..10_000u32)
            .map(|c| (8 * c..8 * c + 8).collect())
            .collect();
        small.push((80_000..80_012).collect());
        let (kept, dense) = split_dense(small, 80_012, 1000);
        assert_eq!(dense, (80_000..80_012).collect::<Vec<u32>>());
        let g = ConflictGraph::from_cliques(80_012, kept.iter().map(|c| &c[..]));
        for how in [Colouring::Greedy, Colouring::Dsatur] {
            let (c, n) = g.colour_with_dense(&dense, how);
            assert_eq!(n as usize, dense.len().max(12), "{how:?}");
            assert!(is_proper(&g, &c));
        }
    }

    /// A vertex's bitset row is its distinct neighbours through the
    /// cliques, and DSATUR on the rows colours levels properly, around a
    /// dense clique too, in about as many colours as the walk (ties fall
    /// otherwise, so not the same colours).
    #[test]
    fn bitset_rows_hold_the_cliques_pairs_and_colour_as_tightly_as_the_walk() {
        let mut rng = crate::sim::Rng::new(23);
        let (mut by_rows, mut by_walk, mut bound) = (0u32, 0u32, 0u32);
        for round in 0..60 {
            let n = 20 + (rng.next_u64() % 700) as usize;
            let (groups, cliques) = grouped_level(&mut rng, n);
            let mut g = ConflictGraph::from_cliques(n, cliques.iter().map(|c| &c[..]));
            let rows = Rows::of(&g);
            for v in 0..n {
                let mut walked = HashSet::new();
                g.for_each_neighbour(v, |u| {
                    walked.insert(u as usize);
                });
                let (lo, row) = rows.row(v);
                let mut listed = HashSet::new();
                for (i, &w) in row.iter().enumerate() {
                    for b in 0..64 {
                        if w >> b & 1 == 1 {
                            listed.insert(64 * (lo + i) + b);
                        }
                    }
                }
                assert_eq!(listed, walked, "round {round}, vertex {v}");
                assert_eq!(rows.degree(v) as usize, walked.len());
            }
            let dense: Vec<u32> = groups.iter().take(3).flatten().copied().collect();
            for d in [&[][..], &dense[..]] {
                let mut colour = vec![u32::MAX; n];
                for (c, &v) in d.iter().enumerate() {
                    colour[v as usize] = c as u32;
                }
                let (a, count) = g.dsatur_on::<2>(colour.clone(), d, RowWalk::new(&rows, &colour));
                assert!(is_proper(&g, &a), "round {round}, dense {}", d.len());
                assert!(a.iter().all(|&c| c < count));
                // The dense clique keeps its colours, and none of its
                // vertices' neighbours takes one of them where it conflicts.
                for (c, &v) in d.iter().enumerate() {
                    assert_eq!(a[v as usize], c as u32);
                }
                g.walk_only = true;
                let (_, walked) = g.dsatur(colour, d);
                g.walk_only = false;
                if d.is_empty() {
                    by_rows += count;
                    by_walk += walked;
                    bound += g.largest_clique();
                }
            }
        }
        // Over the 60 levels: within 2% of the walk's colours.
        assert!(
            bound <= by_rows && 50 * by_rows <= 51 * by_walk,
            "{by_rows} colours against {by_walk}"
        );
    }

    /// Rows are built only where they pay, and only for small graphs.
    #[test]
    fn bitset_rows_only_where_they_pay() {
        // Many overlapping cliques over 200 vertices: the walk visits each
        // clique once per member, the rows a few words per member.
        let cliques: Vec<Vec<u32>> = (0..150u32).map(|i| (i..i + 50).collect()).collect();
        let g = ConflictGraph::from_cliques(200, cliques.iter().map(|c| &c[..]));
        assert!(Rows::paying(&g).is_some());
        // Pairs over a wide range: a word's build for each of two visits.
        let pairs: Vec<[u32; 2]> = (0..1000u32).map(|i| [i, (i * 7 + 500) % 2000]).collect();
        let g = ConflictGraph::from_cliques(2000, pairs.iter().map(|c| &c[..]));
        assert!(Rows::paying(&g).is_none());
        // Past the size bound, never.
        let n = Rows::MAX_VERTICES as u32 + 1;
        let cliques: Vec<Vec<u32>> = (0..n - 64)
            .step_by(8)
            .map(|i| (i..i + 64).collect())
            .collect();
        let g = ConflictGraph::from_cliques(n as usize, cliques.iter().map(|c| &c[..]));
        assert!(Rows::paying(&g).is_none());
    }

    #[test]
    fn union_of_cliques_gets_its_clique_number() {
        // Two K4 joined into a K8 plus two separate K4: chromatic number 8.
        let k8: Vec<u32> = (0..8).collect();
        let a: Vec<u32> = (8..12).collect();
        let b: Vec<u32> = (12..16).collect();
        let g = ConflictGraph::from_cliques(16, [&k8[..], &a[..], &b[..]].into_iter());
        for how in [Colouring::Greedy, Colouring::Dsatur] {
            let (c, n) = g.colour(how);
            assert!(is_proper(&g, &c));
            assert_eq!(n, 8, "{how:?}");
        }
    }

    #[test]
    fn colourings_past_64_and_128_colours_are_proper_and_tight() {
        // Overlapping cliques: K150 on 0..150 and K100 on 100..200 (sharing
        // 50), then a crown graph on 200..216 hung off vertex 0 (its greedy
        // order would take 8 colours, DSATUR 2, which K150 already covers):
        // chromatic number 150. Colours past 64 and past 128 are both used,
        // the two ways a vertex keeps the colours around it.
        let k150: Vec<u32> = (0..150).collect();
        let k100: Vec<u32> = (100..200).collect();
        let mut cliques = vec![k150, k100];
        for i in 0..8u32 {
            for j in 0..8u32 {
                if i != j {
                    cliques.push(vec![200 + 2 * i, 200 + 2 * j + 1]);
                }
            }
            cliques.push(vec![0, 200 + 2 * i]);
        }
        let g = ConflictGraph::from_cliques(216, cliques.iter().map(|c| &c[..]));
        for how in [Colouring::Greedy, Colouring::Dsatur] {
            let (c, n) = g.colour(how);
            assert!(is_proper(&g, &c), "{how:?}");
            assert_eq!(n, 150, "{how:?}");
        }
        // The same with the first 40 as a dense clique (coloured first).
        let dense: Vec<u32> = (0..40).collect();
        let (c, n) = g.colour_with_dense(&dense, Colouring::Dsatur);
        assert!(is_proper(&g, &c));
        assert_eq!(n, 150);
        assert!(dense
            .iter()
            .enumerate()
            .all(|(i, &v)| c[v as usize] == i as u32));
    }

    #[test]
    fn levels_of_hundreds_of_colours_colour_tightly() {
        // K600 on 0..600 and K400 on 300..700 (sharing 300): 600 colours,
        // most past 128, so each vertex's colours grow from a list into a
        // bitset. Vertex 700 sees only three of K600 (a short list, colour 0
        // or one past them), and 701..711 form a path off vertex 699.
        let mut cliques = vec![(0..600).collect::<Vec<u32>>(), (300..700).collect()];
        cliques.push(vec![700, 0]);
        cliques.push(vec![700, 250]);
        cliques.push(vec![700, 599]);
        for v in 699..711u32 {
            cliques.push(vec![v, v + 1]);
        }
        let g = ConflictGraph::from_cliques(712, cliques.iter().map(|c| &c[..]));
        for how in [Colouring::Greedy, Colouring::Dsatur] {
            let (c, n) = g.colour(how);
            assert!(is_proper(&g, &c), "{how:?}");
            assert_eq!(n, 600, "{how:?}");
        }
    }

    /// A graph with a planted colouring: 400 vertices in 8 classes, 800
    /// cliques of 4 vertices of distinct classes at random (near the density
    /// where 8 colours get hard to find). DSATUR alone takes 10 colours here;
    /// the tabu search after it gets back to at most 8 (the planted
    /// colouring is one), properly.
    #[test]
    fn tabu_search_takes_dsatur_down_to_a_planted_colouring() {
        let (n, k) = (400u32, 8u32);
        let mut rng = crate::sim::rng::Rng::new(7);
        let mut cliques = Vec::new();
        for _ in 0..800 {
            let mut classes: Vec<u32> = (0..k).collect();
            for i in (1..k as usize).rev() {
                classes.swap(i, (rng.next_u64() % (i as u64 + 1)) as usize);
            }
            let clique: Vec<u32> = classes[..4]
                .iter()
                .map(|&c| c + k * (rng.next_u64() % (n / k) as u64) as u32)
                .collect();
            cliques.push(clique);
        }
        let g = ConflictGraph::from_cliques(n as usize, cliques.iter().map(|c| &c[..]));
        let (plain, plain_count) = g.dsatur(vec![u32::MAX; n as usize], &[]);
        assert!(is_proper(&g, &plain));
        assert!(plain_count > k, "DSATUR alone: {plain_count} colours");
        let (c, count) = g.colour(Colouring::Dsatur);
        assert!(is_proper(&g, &c));
        assert!(count <= k, "with tabu search: {count} colours");
        assert!(c.iter().all(|&x| x < count));
        // Deterministic: the same frames again.
        assert_eq!(g.colour(Colouring::Dsatur), (c, count));
    }

    fn adjacent(g: &ConflictGraph, a: u32, b: u32) -> bool {
        let mut found = false;
        g.for_each_neighbour(a as usize, |u| found |= u == b);
        found
    }

    #[test]
    fn a_clique_spread_over_listed_cliques_is_found() {
        // K12 listed as its 66 pairs (largest listed clique: 2), beside a
        // 5-cycle (no triangle, 3 colours). Every colouring needs 12: the
        // grown clique is those 12, which tells the search there is nothing
        // to take off.
        let mut cliques: Vec<Vec<u32>> = Vec::new();
        for a in 0..12u32 {
            for b in a + 1..12 {
                cliques.push(vec![a, b]);
            }
        }
        for i in 0..5u32 {
            cliques.push(vec![12 + i, 12 + (i + 1) % 5]);
        }
        let g = ConflictGraph::from_cliques(17, cliques.iter().map(|c| &c[..]));
        assert_eq!(g.largest_clique(), 2);
        let (colour, count) = g.colour(Colouring::Dsatur);
        assert_eq!(count, 12);
        let (mut clique, _) = g.grown_clique(&colour, u64::MAX);
        clique.sort_unstable();
        assert_eq!(clique, (0..12).collect::<Vec<u32>>());
        // The 5-cycle alone: its largest clique is an edge, never more.
        let cycle = ConflictGraph::from_cliques(17, cliques[66..].iter().map(|c| &c[..]));
        let (colour, count) = cycle.colour(Colouring::Dsatur);
        assert_eq!(count, 3);
        assert_eq!(cycle.grown_clique(&colour, u64::MAX).0.len(), 2);
        // Random unions of cliques: what is grown is a clique, within the
        // colours, and a budget of one start's work still grows one.
        let mut rng = crate::sim::rng::Rng::new(11);
        for _ in 0..40 {
            let n = 60u32;
            let cliques: Vec<Vec<u32>> = (0..30)
                .map(|_| {
                    let size = 2 + rng.next_u64() % 6;
                    (0..size)
                        .map(|_| (rng.next_u64() % n as u64) as u32)
                        .collect()
                })
                .map(|mut c: Vec<u32>| {
                    c.sort_unstable();
                    c.dedup();
                    c
                })
                .collect();
            let g = ConflictGraph::from_cliques(n as usize, cliques.iter().map(|c| &c[..]));
            let (colour, count) = g.colour(Colouring::Dsatur);
            for budget in [1, u64::MAX] {
                let (clique, _) = g.grown_clique(&colour, budget);
                assert!(!clique.is_empty() && clique.len() as u32 <= count);
                for (i, &a) in clique.iter().enumerate() {
                    for &b in &clique[i + 1..] {
                        assert!(adjacent(&g, a, b), "{a} and {b} in a grown clique");
                    }
                }
            }
        }
    }

    /// The rows grow the walk's clique, for less work: on the orchestration
    /// bench's level of 256 blocks (dsatur 32 colours, listed cliques of 28)
    /// the walk's eighth of the budget reached a clique of 28 and the search
    /// spent the rest failing; the rows reach the 32 with 5k of work.
    #[test]
    fn a_clique_grown_on_rows_is_the_walks() {
        // Overlapping cliques over a window, as cameras' candidate sets
        // overlap; from sparse (the walk) to dense (the rows).
        let mut rng = crate::sim::rng::Rng::new(23);
        let (mut on_rows, mut rows_work, mut walks_work) = (0, 0, 0);
        for round in 0..40 {
            let n = 40 + (rng.next_u64() % 160) as u32;
            let size = 2 + round % 20;
            let cliques: Vec<Vec<u32>> = (0..n / 2)
                .map(|_| {
                    let at = rng.next_u64() % n as u64;
                    let mut c: Vec<u32> = (0..size)
                        .map(|_| ((at + rng.next_u64() % 32) % n as u64) as u32)
                        .collect();
                    c.sort_unstable();
                    c.dedup();
                    c
                })
                .collect();
            let mut g = ConflictGraph::from_cliques(n as usize, cliques.iter().map(|c| &c[..]));
            let (colour, _) = g.colour_within(&[], Colouring::Dsatur, 0);
            let paying = Rows::paying(&g).is_some();
            on_rows += paying as u32;
            let (grown, work) = g.grown_clique(&colour, u64::MAX);
            g.walk_only = true;
            let (walk, walk_work) = g.grown_clique(&colour, u64::MAX);
            assert_eq!(grown, walk, "round {round}: n {n}, cliques of {size}");
            if paying {
                (rows_work, walks_work) = (rows_work + work, walks_work + walk_work);
            }
        }
        assert!((10..40).contains(&on_rows), "{on_rows} of 40 on rows");
        // Where the rows pay, the same cliques for under a third of the work
        // (a few times more on the sparsest, 10x on the densest).
        assert!(
            3 * rows_work < walks_work,
            "{rows_work} against {walks_work}"
        );
    }

    #[test]
    fn shared_clique_lists_count_each_neighbour_and_search_the_same() {
        // Overlapping cliques (as cameras' conflict sets overlap): each
        // vertex's list holds every neighbour once, with the number of listed
        // cliques holding both, in the order of the walk's first visits; and
        // a drop of the search on the lists makes the same moves, counting
        // the same work, as on the cliques.
        let mut rng = crate::sim::rng::Rng::new(5);
        let mut searched = 0;
        for round in 0..30 {
            let n = 80u32;
            let cliques: Vec<Vec<u32>> = (0..60)
                .map(|_| {
                    let at = rng.next_u64() % n as u64;
                    let size = 2 + rng.next_u64() % 9;
                    let mut c: Vec<u32> = (0..size)
                        .map(|_| ((at + rng.next_u64() % 12) % n as u64) as u32)
                        .collect();
                    c.sort_unstable();
                    c.dedup();
                    c
                })
                .collect();
            let g = ConflictGraph::from_cliques(n as usize, cliques.iter().map(|c| &c[..]));
            let lists = g.shared_cliques();
            let mut met = vec![u32::MAX; n as usize];
            for v in 0..n {
                let mut first: Vec<u32> = Vec::new();
                g.for_each_neighbour(v as usize, |u| {
                    if !first.contains(&u) {
                        first.push(u);
                    }
                });
                let want: Vec<(u32, u32)> = first
                    .iter()
                    .map(|&u| {
                        let shared = cliques
                            .iter()
                            .filter(|c| c.len() > 1 && c.contains(&u) && c.contains(&v))
                            .count();
                        (u, shared as u32)
                    })
                    .collect();
                assert_eq!(lists.of(v as usize), &want[..], "round {round}, vertex {v}");
                let mut distinct = Vec::new();
                g.walk::<false>(v as usize, &mut met, |u| distinct.push(u));
                assert_eq!(distinct, first, "round {round}, vertex {v}");
            }
            let (colour, count) = g.colour_within(&[], Colouring::Dsatur, 0);
            if count < 3 {
                continue;
            }
            searched += 1;
            for budget in [2_000, 200_000] {
                let run = |lists: Option<&SharedCliques>| {
                    let mut rng = crate::sim::rng::Rng::new(round);
                    g.tabu_drop(&colour, count, budget, lists, &mut rng)
                };
                assert_eq!(
                    run(Some(&lists)),
                    run(None),
                    "round {round}, budget {budget}"
                );
            }
        }
        assert!(searched > 20, "{searched} rounds searched");
    }

    #[test]
    fn dsatur_beats_greedy_on_a_crown_graph() {
        // Crown graph: u_i ~ v_j for i != j. Greedy in the order u0 v0 u1 v1 ...
        // uses n colours; the graph is bipartite, and DSATUR finds 2.
        let n = 6u32;
        let mut cliques = Vec::new();
        for i in 0..n {
            for j in 0..n {
                if i != j {
                    cliques.push(vec![2 * i, 2 * j + 1]);
                }
            }
        }
        let g = ConflictGraph::from_cliques(2 * n as usize, cliques.iter().map(|c| &c[..]));
        let (cg, ng) = g.colour(Colouring::Greedy);
        let (cd, nd) = g.colour(Colouring::Dsatur);
        assert!(is_proper(&g, &cg) && is_proper(&g, &cd));
        assert_eq!(ng, n);
        assert_eq!(nd, 2);
    }
}
