//! Hover upper bound (MODEL.md fact 6) and the global 2-D search it needs.
//!
//! Dropping all coupling between slots except reachability gives
//! `UB = (1/S) Σ_s max { [F_s(q)]⁺ : ||q − start|| ≤ (s−1)D, ||q − end|| ≤ (S−s+1)D }`.
//! Each maximum is found by a grid over the only region where it can lie, refined locally
//! from the best cells by a compass search. The region is cut by the envelope
//! `F_s(q) ≤ log2(1 + ρ d_d^−κ P G_d/σ_d²) − log2(1 + min b·c)` with `G_d ≥ ||h_d||²`: no point
//! farther from the device than the envelope allows can beat the best value already seen.
//! The grid spacing is a fraction of the beam's spatial period `H/(Nt·δ)` (a move of `dq`
//! changes a direction cosine by at most `|dq|/H`).

use std::collections::HashMap;

use crate::channel::{ChannelField, Link};
use crate::model::{ChannelModel, Point2};

use super::slot::SlotProblem;
use super::{BoundInfo, Control};

/// Samples per beam lobe width along each axis.
const SAMPLES_PER_LOBE: f64 = 3.0;
/// Grid points of one search at most; beyond it the spacing grows (and is reported).
const MAX_POINTS_PER_SEARCH: usize = 250_000;
/// Grid points of one whole bound at most, shared among the per-slot searches.
const MAX_POINTS_TOTAL: usize = 4_000_000;
/// Best cells refined locally.
const REFINE_STARTS: usize = 8;
/// Chunks of cells [`bounded_global_max`] orders at a time.
const SORTED_CHUNKS: usize = 16;

/// An intersection of discs `||q − centre|| ≤ radius`.
#[derive(Debug, Clone)]
pub struct DiscSet {
    pub discs: Vec<(Point2, f64)>,
}

impl DiscSet {
    pub fn contains(&self, q: Point2) -> bool {
        self.discs.iter().all(|(c, r)| (q[0] - c[0]).hypot(q[1] - c[1]) <= *r)
    }

    /// A point of the set near `q`: alternating projections onto the violated discs (exact for
    /// one disc). Lets the local search slide along a boundary instead of stalling on it.
    pub fn pull_in(&self, mut q: Point2) -> Option<Point2> {
        for _ in 0..64 {
            let mut moved = false;
            for (c, r) in &self.discs {
                let d = (q[0] - c[0]).hypot(q[1] - c[1]);
                if d > *r {
                    if *r < 0.0 {
                        return None;
                    }
                    let f = if d > 0.0 { r / d * (1.0 - 1e-12) } else { 0.0 };
                    q = [c[0] + (q[0] - c[0]) * f, c[1] + (q[1] - c[1]) * f];
                    moved = true;
                }
            }
            if !moved {
                return Some(q);
            }
        }
        self.contains(q).then_some(q)
    }

    /// Axis-aligned box containing the set, `None` if two discs' boxes miss each other.
    pub fn bounding_box(&self) -> Option<([f64; 2], [f64; 2])> {
        let mut lo = [f64::NEG_INFINITY; 2];
        let mut hi = [f64::INFINITY; 2];
        for (c, r) in &self.discs {
            for k in 0..2 {
                lo[k] = lo[k].max(c[k] - r);
                hi[k] = hi[k].min(c[k] + r);
            }
        }
        (lo[0] <= hi[0] && lo[1] <= hi[1] && lo.iter().chain(&hi).all(|v| v.is_finite())).then_some((lo, hi))
    }
}

/// Result of one global search.
#[derive(Debug, Clone, Copy)]
pub struct SearchResult {
    pub point: Point2,
    pub value: f64,
    pub spacing_m: f64,
    pub grid_points: usize,
}

/// Maximise `f` over `set`: grid with the requested spacing (coarsened to respect
/// `max_points`), then compass search from the best cells. `seeds` are feasible points that
/// give a first lower bound; `radius_for(lb)` bounds the distance from `centre` at which a
/// value above `lb` can still exist.
pub fn global_max(
    f: &(dyn Fn(Point2) -> Option<f64> + Sync),
    set: &DiscSet,
    seeds: &[Point2],
    centre: Point2,
    radius_for: &dyn Fn(f64) -> f64,
    spacing_m: f64,
    max_points: usize,
) -> Option<SearchResult> {
    global_max_threads(f, set, seeds, centre, radius_for, spacing_m, max_points, 1)
}

/// [`global_max`] with the grid rows and the local refinements spread over `threads` threads;
/// rows and starts are combined in index order, so the result does not depend on `threads`.
#[allow(clippy::too_many_arguments)]
pub fn global_max_threads(
    f: &(dyn Fn(Point2) -> Option<f64> + Sync),
    set: &DiscSet,
    seeds: &[Point2],
    centre: Point2,
    radius_for: &dyn Fn(f64) -> f64,
    spacing_m: f64,
    max_points: usize,
    threads: usize,
) -> Option<SearchResult> {
    let best = seeded_best(f, set, seeds);
    let Some((grid, hi)) = grid_for(set, best, centre, radius_for, spacing_m, max_points) else {
        return best.map(|(point, value)| SearchResult { point, value, spacing_m, grid_points: 0 });
    };
    let rows = super::parallel_map(grid.nx, threads, |i| {
        let mut cells = Vec::new();
        let mut count = 0usize;
        for j in 0..grid.ny {
            let q = grid.point(i, j, hi);
            if !grid.cut.contains(q) {
                continue;
            }
            count += 1;
            if let Some(v) = f(q) {
                cells.push((v, q));
            }
        }
        (count, cells)
    });
    let count: usize = rows.iter().map(|r| r.0).sum();
    let cells: Vec<(f64, Point2)> = rows.into_iter().flat_map(|r| r.1).collect();
    refine(f, set, cells, best, grid.h, count, threads)
}

/// The grid of [`global_max_threads`] (its cut set, spacing and size) from the seeds' best
/// point: `None` when the cut set is empty.
struct Grid {
    cut: DiscSet,
    lo: [f64; 2],
    h: f64,
    nx: usize,
    ny: usize,
}

impl Grid {
    fn point(&self, i: usize, j: usize, hi: [f64; 2]) -> Point2 {
        [(self.lo[0] + i as f64 * self.h).min(hi[0]), (self.lo[1] + j as f64 * self.h).min(hi[1])]
    }
}

/// [`global_max_threads`] for an `f` that is costly beside a cheap upper bound `upper ≥ f`
/// (where `f` is defined): the grid evaluates `upper` at every cell and `f` only at the cells,
/// best `upper` first, whose `upper` is above the best `f` found so far (no other cell can hold
/// a better grid value); the local refinements climb `f`. The cells are taken in chunks, each
/// on `threads` threads, so the result does not depend on the thread count.
#[allow(clippy::too_many_arguments)]
pub fn bounded_global_max(
    f: &(dyn Fn(Point2) -> Option<f64> + Sync),
    upper: &(dyn Fn(Point2) -> Option<f64> + Sync),
    set: &DiscSet,
    seeds: &[Point2],
    centre: Point2,
    radius_for: &dyn Fn(f64) -> f64,
    spacing_m: f64,
    max_points: usize,
    threads: usize,
) -> Option<SearchResult> {
    let best = seeded_best(f, set, seeds);
    let Some((grid, hi)) = grid_for(set, best, centre, radius_for, spacing_m, max_points) else {
        return best.map(|(point, value)| SearchResult { point, value, spacing_m, grid_points: 0 });
    };
    let rows = super::parallel_map(grid.nx, threads, |i| {
        let mut out = Vec::new();
        let mut count = 0usize;
        for j in 0..grid.ny {
            let q = grid.point(i, j, hi);
            if !grid.cut.contains(q) {
                continue;
            }
            count += 1;
            if let Some(u) = upper(q) {
                out.push((u, q));
            }
        }
        (count, out)
    });
    let count: usize = rows.iter().map(|r| r.0).sum();
    let mut bounded: Vec<(f64, Point2)> = rows.into_iter().flat_map(|r| r.1).collect();
    // Best `upper` first, ties by position: a total order on the distinct cells. The loop
    // below usually stops after a few chunks, so the cells are ordered a batch at a time
    // (select, then sort the batch), which gives the full sort's sequence: sorting all of them
    // was 14% of a LoS CRB solve.
    let order = |a: &(f64, Point2), b: &(f64, Point2)| b.0.total_cmp(&a.0).then(a.1[0].total_cmp(&b.1[0])).then(a.1[1].total_cmp(&b.1[1]));
    let mut cells: Vec<(f64, Point2)> = Vec::new();
    let mut lb = best.map_or(f64::NEG_INFINITY, |b| b.1);
    let chunk = 64 * threads.max(1);
    let mut rest: &mut [(f64, Point2)] = &mut bounded;
    'batches: while !rest.is_empty() {
        let batch_len = (SORTED_CHUNKS * chunk).min(rest.len());
        if batch_len < rest.len() {
            rest.select_nth_unstable_by(batch_len, order);
        }
        let (batch, tail) = std::mem::take(&mut rest).split_at_mut(batch_len);
        batch.sort_by(order);
        for part in batch.chunks(chunk) {
            // Every cell left has `upper` at most this one's: none of them can beat `lb`, nor
            // be among the best cells the refinements start from once enough of those are found.
            if part[0].0 <= lb && cells.len() >= REFINE_STARTS {
                break 'batches;
            }
            let values = super::parallel_map(part.len(), threads, |i| f(part[i].1));
            for (v, &(_, q)) in values.into_iter().zip(part.iter()) {
                if let Some(v) = v {
                    lb = lb.max(v);
                    cells.push((v, q));
                }
            }
        }
        rest = tail;
    }
    refine(f, set, cells, best, grid.h, count, threads)
}

/// The best of the seeds. They are pulled into `set` first: a trajectory point that rounding put
/// a hair outside a disc still counts, and a hint such as the device position becomes its
/// nearest set point.
fn seeded_best(f: &(dyn Fn(Point2) -> Option<f64> + Sync), set: &DiscSet, seeds: &[Point2]) -> Option<(Point2, f64)> {
    let mut best: Option<(Point2, f64)> = None;
    for p in seeds.iter().filter_map(|&p| set.pull_in(p)) {
        if let Some(v) = f(p) {
            if best.is_none_or(|(_, b)| v > b) {
                best = Some((p, v));
            }
        }
    }
    best
}

/// The grid over `set` cut by the envelope of the seeds' best value (see
/// [`global_max_threads`]), and its upper corner.
fn grid_for(set: &DiscSet, best: Option<(Point2, f64)>, centre: Point2, radius_for: &dyn Fn(f64) -> f64, spacing_m: f64, max_points: usize) -> Option<(Grid, [f64; 2])> {
    let mut cut = set.clone();
    if let Some((_, lb)) = best {
        let r = radius_for(lb);
        if r.is_finite() {
            cut.discs.push((centre, r));
        }
    }
    let (lo, hi) = cut.bounding_box()?;
    let area = ((hi[0] - lo[0]) * (hi[1] - lo[1])).max(0.0);
    let mut h = spacing_m;
    if area / (h * h) > max_points as f64 {
        h = (area / max_points as f64).sqrt();
    }
    let nx = ((hi[0] - lo[0]) / h).ceil() as usize + 1;
    let ny = ((hi[1] - lo[1]) / h).ceil() as usize + 1;
    Some((Grid { cut, lo, h, nx, ny }, hi))
}

/// The refinement of a grid search: compass searches from the best distinct cells (and the
/// seeds' best point), in two phases (see below).
fn refine(
    f: &(dyn Fn(Point2) -> Option<f64> + Sync),
    set: &DiscSet,
    mut cells: Vec<(f64, Point2)>,
    mut best: Option<(Point2, f64)>,
    h: f64,
    count: usize,
    threads: usize,
) -> Option<SearchResult> {
    // Only the best few distinct cells are refined: order a prefix, not the whole grid (a
    // stable sort of that prefix keeps grid order among equal values, as a full sort would).
    let by_value = |a: &(f64, Point2), b: &(f64, Point2)| b.0.total_cmp(&a.0);
    let mut prefix = (64 * REFINE_STARTS).min(cells.len());
    let starts: Vec<Point2> = loop {
        if prefix < cells.len() {
            let mut head: Vec<(f64, Point2)> = cells.clone();
            head.select_nth_unstable_by(prefix, by_value);
            head.truncate(prefix + 1);
            head.sort_by(|a, b| by_value(a, b).then(a.1[0].total_cmp(&b.1[0])).then(a.1[1].total_cmp(&b.1[1])));
            let picked = distinct_starts(&head[..prefix], h);
            if picked.len() >= REFINE_STARTS {
                break picked;
            }
            prefix = (prefix * 4).min(cells.len());
        } else {
            cells.sort_by(|a, b| by_value(a, b).then(a.1[0].total_cmp(&b.1[0])).then(a.1[1].total_cmp(&b.1[1])));
            break distinct_starts(&cells, h);
        }
    };
    let mut starts = starts;
    if let Some((p, _)) = best {
        starts.push(p);
    }
    // Two phases: every start climbs to a step of h/2⁸, where its value is within ~(1/256)² of
    // the lobe's variation from its local maximum; only the starts that can still matter (within
    // COARSE_MARGIN of the best) go on to the fine floor. Refining every start to the fine floor
    // was 43% of the main job.
    let coarse = super::parallel_map(starts.len(), threads, |i| compass(f, set, starts[i], h, h / 256.0));
    let best_coarse = coarse.iter().map(|c| c.1).fold(f64::NEG_INFINITY, f64::max);
    let cut_value = best_coarse - COARSE_MARGIN * best_coarse.abs() - 1e-12;
    // Starts on one plateau often climb to the very same coarse point: its fine search, a
    // function of that point and step alone, runs once (the result is the same as running it
    // for each; on the Rician preset's stream hover point four of the five were one point).
    let mut go_on: Vec<usize> = Vec::new();
    for i in (0..coarse.len()).filter(|&i| coarse[i].1 >= cut_value) {
        let same = |j: &usize| coarse[*j].0[0].to_bits() == coarse[i].0[0].to_bits() && coarse[*j].0[1].to_bits() == coarse[i].0[1].to_bits() && coarse[*j].2.to_bits() == coarse[i].2.to_bits();
        if !go_on.iter().any(same) {
            go_on.push(i);
        }
    }
    let fine = super::parallel_map(go_on.len(), threads, |j| {
        let (p, _, step) = coarse[go_on[j]];
        compass(f, set, p, step, fine_floor(h, p))
    });
    for (p, v, _) in coarse.into_iter().chain(fine) {
        if best.is_none_or(|(_, b)| v > b) {
            best = Some((p, v));
        }
    }
    best.map(|(point, value)| SearchResult { point, value, spacing_m: h, grid_points: count })
}

/// Up to [`REFINE_STARTS`] cells from `sorted` (best first), each more than two spacings from
/// the ones already picked, so the refinements explore different peaks.
fn distinct_starts(sorted: &[(f64, Point2)], h: f64) -> Vec<Point2> {
    let mut starts: Vec<Point2> = Vec::new();
    for &(_, q) in sorted {
        if starts.len() >= REFINE_STARTS {
            break;
        }
        if starts.iter().all(|s| (s[0] - q[0]).hypot(s[1] - q[1]) > 2.0 * h) {
            starts.push(q);
        }
    }
    starts
}

/// Starts whose coarse value is below the best coarse value by more than this (relative) stop
/// at the coarse step: a compass point whose eight neighbours at step `h/256` are all lower is
/// within about `(1/256)²` of the lobe's variation from its local maximum, far below this margin.
const COARSE_MARGIN: f64 = 1e-3;

/// The finest compass step: a millionth of the grid spacing. Near a smooth maximum the value
/// missed is ~ curvature·step², far below the 1e-12 relative the bound is compared at, and
/// every further halving costs eight evaluations.
fn fine_floor(step0: f64, p: Point2) -> f64 {
    (1e-6 * step0).max(1e-10 * (1.0 + p[0].abs().max(p[1].abs())))
}

/// Derivative-free local ascent inside `set` from `start` with first step `step0`: try ±step
/// along x, y and the diagonals, halve on failure, stop once the step is below `floor`.
/// Returns the point, its value and the step reached.
///
/// A move's way back, and corners that two steps share, land on points evaluated before, bit
/// for bit: 19% of the evaluations of the Rician preset's CRB hover point (`joint`, 0.00296°)
/// and 16% of its rate hover point. Their values are remembered for the run, not recomputed, so
/// the ascent is the one without the memory.
fn compass(f: &(dyn Fn(Point2) -> Option<f64> + Sync), set: &DiscSet, start: Point2, step0: f64, floor: f64) -> (Point2, f64, f64) {
    let bits = |q: Point2| [q[0].to_bits(), q[1].to_bits()];
    let mut known: HashMap<[u64; 2], Option<f64>> = HashMap::new();
    let mut p = start;
    let first = f(p);
    known.insert(bits(p), first);
    let mut v = first.unwrap_or(f64::NEG_INFINITY);
    let mut step = step0;
    let r = std::f64::consts::FRAC_1_SQRT_2;
    let dirs = [[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0], [r, r], [-r, r], [r, -r], [-r, -r]];
    let mut evals = 0;
    while step > floor && evals < 4000 {
        let mut moved = false;
        for d in &dirs {
            evals += 1;
            let Some(q) = set.pull_in([p[0] + step * d[0], p[1] + step * d[1]]) else {
                continue;
            };
            if let Some(w) = *known.entry(bits(q)).or_insert_with(|| f(q)) {
                if w > v {
                    p = q;
                    v = w;
                    moved = true;
                    break;
                }
            }
        }
        if !moved {
            step *= 0.5;
        }
    }
    (p, v, step)
}

/// The set of slot `s` (0-based): reach discs and a superset of the sensing region.
pub fn slot_set(field: &ChannelField<'_>, s: usize) -> DiscSet {
    let sys = field.sys;
    let d = sys.max_step_m;
    let mut discs = vec![(sys.start_m, s as f64 * d), (sys.end_m, (sys.slots - s) as f64 * d)];
    if let Some(r) = super::region::FeasibleRegion::sensing_radius(sys, field.max_sensing_gain_product(s)) {
        // Exactly the full-power sensing disc (LoS) or a superset of it (Rician, maximal gains):
        // no inflation, so that points pulled onto its boundary stay feasible for `F_s`.
        discs.push((sys.target_m[s], r));
    } else {
        discs.push((sys.target_m[s], -1.0)); // empty
    }
    DiscSet { discs }
}

/// Slot `s`'s set with the reach discs widened to the whole mission: the points reachable from
/// the start within `S−1` steps that can still reach the end, inside slot `s`'s sensing disc
/// (where a hover point, or a maximum shared by every slot, must lie).
pub fn mission_set(field: &ChannelField<'_>, s: usize) -> DiscSet {
    let sys = field.sys;
    let mut set = slot_set(field, s);
    set.discs[0].1 = (sys.slots as f64 - 1.0) * sys.max_step_m;
    set.discs[1].1 = sys.slots as f64 * sys.max_step_m;
    set
}

/// Grid spacing for this scenario.
pub fn default_spacing(field: &ChannelField<'_>) -> f64 {
    let sys = field.sys;
    sys.altitude_m / (sys.tx_antennas as f64 * sys.spacing_wavelengths).max(0.5) / SAMPLES_PER_LOBE
}

/// Envelope radius: beyond this horizontal distance from the device, `F_s < lb`.
pub fn envelope_radius(field: &ChannelField<'_>, s: usize, lb: f64) -> f64 {
    let sys = field.sys;
    // Eve's rate is at least log2(1 + b·c): with |h_eᴴw|² ≥ c, b·c = K·d_e^{2α−κ}. Where sensing
    // bounds another vector than the leak, a beam can meet it and leak nothing: no floor.
    let k = sys.ref_gain / sys.noise_eve_w * sys.min_echo_snr * sys.noise_echo_w
        / (sys.reflection_gain * sys.ref_gain * sys.ref_gain * field.max_gain(s, Link::TargetRx));
    let expo = 2.0 * sys.alpha - sys.kappa;
    let eve_floor = if expo <= 0.0 || field.sensing_apart() {
        0.0 // b·c grows without bound only as d_e → 0; at large d_e it vanishes, so no floor
    } else {
        (k * sys.altitude_m.powf(expo)).ln_1p() / std::f64::consts::LN_2
    };
    envelope_radius_above(field, s, lb, eve_floor)
}

/// Beyond this horizontal distance from the device no transmission keeps more than `lb`
/// secret when the Eve's rate is at least `eve_floor`: the device's rate at full power and
/// its largest gain, `log2(1 + ρ d^−κ P G_d/σ_d²)`, falls below `lb + eve_floor`. With
/// `eve_floor = 0` it bounds the secrecy capacity (fact 12), so every design.
pub fn envelope_radius_above(field: &ChannelField<'_>, s: usize, lb: f64, eve_floor: f64) -> f64 {
    let sys = field.sys;
    let need = lb + eve_floor;
    if need <= 0.0 {
        return f64::INFINITY;
    }
    let g_d = field.max_gain(s, Link::Device);
    let d_max = (sys.ref_gain * sys.power_w * g_d / ((need.exp2() - 1.0) * sys.noise_device_w)).powf(1.0 / sys.kappa);
    let h2 = sys.altitude_m * sys.altitude_m;
    if d_max * d_max <= h2 {
        0.0
    } else {
        (d_max * d_max - h2).sqrt()
    }
}

/// The hover upper bound. `seeds[s]` are feasible points for slot `s` (e.g. a projected
/// trajectory); they give each search its first lower bound. `None` when cancelled or out of
/// time: a bound over only some slots is no bound.
///
/// `extra_seeds` (e.g. the solution found) seed each slot's search too. A seed is a feasible
/// point of its slot, so every per-slot maximum is at least the solution's value there and the
/// bound is never below that solution; a better first lower bound also shrinks the envelope cut.
pub fn hover_bound_with_seeds(problem: &dyn SlotProblem, seeds: &[Point2], control: &Control) -> Option<BoundInfo> {
    hover_bound_with_extra_seeds(problem, seeds, &[], control)
}

/// [`hover_bound_with_seeds`] with a second trajectory of seeds. The searches maximise the
/// problem's [`SlotProblem::value_bound`] (the value itself where that is a global optimum).
pub fn hover_bound_with_extra_seeds(problem: &dyn SlotProblem, seeds: &[Point2], extra_seeds: &[Point2], control: &Control) -> Option<BoundInfo> {
    let field = problem.field();
    let sys = field.sys;
    let s_count = sys.slots;
    let spacing = default_spacing(field);
    let per_search = (MAX_POINTS_TOTAL / s_count.max(1)).clamp(5_000, MAX_POINTS_PER_SEARCH);
    let mut per_slot = vec![f64::NEG_INFINITY; s_count];
    let mut grid_points = 0;
    let mut searches = 0;
    let mut coarsest: f64 = 0.0;
    let one_function = sys.model == ChannelModel::Los && sys.static_nodes;

    let search_slot = |s: usize, set: &DiscSet, seed_pts: &[Point2], budget: usize| {
        let f = |q: Point2| problem.value_bound(s, q);
        let radius = |lb: f64| problem.envelope_radius(s, lb);
        if problem.prunes() {
            // The slots' searches already run on the threads.
            let upper = |q: Point2| problem.pruning_bound(s, q);
            return bounded_global_max(&f, &upper, set, seed_pts, sys.device_m[s], &radius, spacing, budget, 1);
        }
        global_max(&f, set, seed_pts, sys.device_m[s], &radius, spacing, budget)
    };

    // Static LoS: one function; its maximum over the union of the slot sets serves every slot
    // whose own set contains the maximiser.
    let shared = if one_function {
        let union = mission_set(field, 0);
        let mut seed_pts: Vec<Point2> = seeds.to_vec();
        seed_pts.extend_from_slice(extra_seeds);
        seed_pts.push(sys.device_m[0]);
        searches += 1;
        let r = search_slot(0, &union, &seed_pts, MAX_POINTS_PER_SEARCH);
        if let Some(r) = r {
            grid_points += r.grid_points;
            coarsest = coarsest.max(r.spacing_m);
        }
        r
    } else {
        None
    };

    // Per-slot searches are independent: run them on `control.threads` threads, each result
    // stored at its slot, and reduce in slot order so the bound does not depend on the count.
    enum Slot {
        Shared(f64),
        Start(f64),
        Searched(Option<SearchResult>),
        Stopped,
    }
    let outcomes = super::parallel_map(s_count, control.threads, |s| {
        if control.cancelled() || control.out_of_time() {
            return Slot::Stopped;
        }
        let set = slot_set(field, s);
        if let Some(r) = shared {
            if set.contains(r.point) {
                return Slot::Shared(r.value);
            }
        }
        if s == 0 {
            return Slot::Start(problem.value_bound(0, sys.start_m).unwrap_or(f64::NEG_INFINITY));
        }
        let mut seed_pts = vec![sys.device_m[s]];
        if let Some(&p) = seeds.get(s) {
            seed_pts.push(p);
        }
        if let Some(&p) = extra_seeds.get(s) {
            seed_pts.push(p);
        }
        Slot::Searched(search_slot(s, &set, &seed_pts, per_search))
    });
    for (s, outcome) in outcomes.into_iter().enumerate() {
        match outcome {
            Slot::Stopped => return None,
            Slot::Shared(v) | Slot::Start(v) => per_slot[s] = v,
            Slot::Searched(r) => {
                searches += 1;
                if let Some(r) = r {
                    grid_points += r.grid_points;
                    coarsest = coarsest.max(r.spacing_m);
                    per_slot[s] = r.value;
                }
            }
        }
    }
    Some(BoundInfo {
        grid_spacing_m: coarsest.max(if searches == 0 { 0.0 } else { spacing }),
        grid_points,
        searches,
        per_slot_bps_hz: per_slot,
        per_device_slot_bps_hz: None,
    })
}
