//! The TDMA schedule of MODEL.md §8 for a fixed trajectory (fact 7), and the same LP with
//! most rows of the schedule held fixed (what `joint`'s trial steps evaluate).
//!
//! Input: per-device, per-slot values `F[k][s] ≥ 0` (bps/Hz, already clipped at zero) and
//! weights `w_k > 0`. Output: fractions `a[s][k] ≥ 0` with `Σ_k a[s][k] = 1` and the objective
//!
//! ```text
//!   weighted_sum:  Σ_k w_k R̄_k,         a[s][k] = 1 for k = argmax_k w_k F[k][s] (lowest k on ties)
//!   max_min:       min_k R̄_k / w_k,     the LP  max t  s.t. (1/S) Σ_s a[s][k] F[k][s] ≥ w_k t,
//!                                                         Σ_k a[s][k] = 1,  a ≥ 0
//! ```
//!
//! with `R̄_k = (1/S) Σ_s a[s][k] F[k][s]`. The LP has `KS + 1` variables and goes to Clarabel.
//! Its dual multipliers `μ_k` of the rate rows satisfy `Σ_k μ_k w_k = 1`, so `λ_k = μ_k w_k` is
//! the simplex point of fact 7's dual form `V = min_λ (1/S) Σ_s max_k (λ_k/w_k) F[k][s]`.

use crate::model::Objective;

use super::conic::{Affine, Budget, ConicProgram, ConicStatus};

/// A schedule and what it achieves.
#[derive(Debug, Clone, PartialEq)]
pub struct Schedule {
    /// `a[s][k]`: S rows of K fractions, each row summing to 1.
    pub fractions: Vec<Vec<f64>>,
    /// The objective of these fractions, recomputed from them (not the LP's `t`), bps/Hz.
    pub value: f64,
    /// Fact 7's dual point `λ` (simplex) for `max_min`; the weights normalised for `weighted_sum`.
    pub lambda: Vec<f64>,
}

/// `R̄_k = (1/S) Σ_s a[s][k] F[k][s]` for every device.
pub fn device_rates(values: &[Vec<f64>], fractions: &[Vec<f64>]) -> Vec<f64> {
    let slots = fractions.len().max(1) as f64;
    (0..values.len())
        .map(|k| values[k].iter().zip(fractions).map(|(f, a)| a[k] * f).sum::<f64>() / slots)
        .collect()
}

/// The objective of device rates `R̄`.
pub fn objective_value(objective: Objective, weights: &[f64], rates: &[f64]) -> f64 {
    match objective {
        Objective::MaxMin => rates.iter().zip(weights).map(|(r, w)| r / w).fold(f64::INFINITY, f64::min),
        Objective::WeightedSum => rates.iter().zip(weights).map(|(r, w)| r * w).sum(),
    }
}

/// The optimal schedule for values `F[k][s]` (K rows of S values, each ≥ 0).
pub fn optimal(objective: Objective, weights: &[f64], values: &[Vec<f64>], budget: &Budget) -> Schedule {
    match objective {
        Objective::WeightedSum => weighted_sum(weights, values),
        Objective::MaxMin => max_min(weights, values, budget),
    }
}

fn weighted_sum(weights: &[f64], values: &[Vec<f64>]) -> Schedule {
    let k_count = values.len();
    let slots = values.first().map_or(0, Vec::len);
    let fractions: Vec<Vec<f64>> = (0..slots)
        .map(|s| {
            let mut best = 0;
            for k in 1..k_count {
                if weights[k] * values[k][s] > weights[best] * values[best][s] {
                    best = k;
                }
            }
            let mut row = vec![0.0; k_count];
            row[best] = 1.0;
            row
        })
        .collect();
    let rates = device_rates(values, &fractions);
    let total: f64 = weights.iter().sum();
    Schedule {
        value: objective_value(Objective::WeightedSum, weights, &rates),
        lambda: weights.iter().map(|w| w / total).collect(),
        fractions,
    }
}

/// The fractions of a schedule with every row made exactly a point of the simplex: negatives
/// (interior-point rounding) set to zero, the row rescaled to sum to 1; an empty row (all
/// zero) goes to `fallback`.
fn normalise_rows(fractions: &mut [Vec<f64>], fallback: usize) {
    for row in fractions.iter_mut() {
        for a in row.iter_mut() {
            if !a.is_finite() || *a < 0.0 {
                *a = 0.0;
            }
        }
        let sum: f64 = row.iter().sum();
        if sum > 0.0 {
            row.iter_mut().for_each(|a| *a /= sum);
        } else {
            row.iter_mut().for_each(|a| *a = 0.0);
            row[fallback] = 1.0;
        }
    }
}

/// The schedule that gives device `k` the share `w_k / Σ w` of every slot: feasible for the LP,
/// and what the LP falls back to when Clarabel gives no usable answer.
pub fn proportional(weights: &[f64], slots: usize) -> Vec<Vec<f64>> {
    let total: f64 = weights.iter().sum();
    vec![weights.iter().map(|w| w / total).collect(); slots]
}

/// The max–min LP with only the rows `free` of the schedule as variables, every other row
/// fixed at `base` (`free` = every slot: the LP of fact 7). Returns the fractions (the free rows
/// normalised onto the simplex, the others copied) and the dual point `λ`; `None` when Clarabel
/// gives no usable answer.
///
/// Variables: `a[i][k]` of the `i`-th free slot at `i·K + k`, then `t`; rate row `k` reads
/// `(1/w_k)·(1/S)·(Σ_{s∉free} base[s][k] F[k][s] + Σ_i a[i][k] F[k][free_i]) − t ≥ 0`.
fn max_min_lp(weights: &[f64], values: &[Vec<f64>], base: &[Vec<f64>], free: &[usize], budget: &Budget) -> Option<(Vec<Vec<f64>>, Vec<f64>)> {
    let k_count = values.len();
    let slots = values.first().map_or(0, Vec::len);
    let t = free.len() * k_count;
    let mut lp = ConicProgram::new(t + 1);
    lp.linear_cost(t, -1.0);
    let inv_s = 1.0 / slots.max(1) as f64;
    let mut is_free = vec![false; slots];
    free.iter().for_each(|&s| is_free[s] = true);
    // Scale each rate row by 1/w_k: the rows then read R̄_k/w_k − t ≥ 0, all of one magnitude
    // whatever the weights (1 and 1e-6 in one scenario are allowed).
    let rate_rows: Vec<Affine> = (0..k_count)
        .map(|k| {
            let fixed: f64 = (0..slots).filter(|&s| !is_free[s]).map(|s| base[s][k] * values[k][s]).sum();
            let mut e = Affine { terms: vec![(t, -1.0)], constant: fixed * inv_s / weights[k] };
            for (i, &s) in free.iter().enumerate() {
                let f = values[k][s] * inv_s / weights[k];
                if f != 0.0 {
                    e.terms.push((i * k_count + k, f));
                }
            }
            e
        })
        .collect();
    let first_rate_row = lp.rows_so_far();
    lp.nonneg(&rate_rows);
    let simplex: Vec<Affine> = (0..free.len())
        .map(|i| Affine { terms: (0..k_count).map(|k| (i * k_count + k, 1.0)).collect(), constant: -1.0 })
        .collect();
    lp.equal_zero(&simplex);
    let positive: Vec<Affine> = (0..t).map(Affine::var).collect();
    lp.nonneg(&positive);
    let sol = lp.solve(budget);
    match sol.status {
        ConicStatus::Solved { .. } => {
            let mut fractions = base.to_vec();
            for (i, &s) in free.iter().enumerate() {
                fractions[s] = (0..k_count).map(|k| sol.x[i * k_count + k]).collect();
            }
            normalise_rows(&mut fractions, 0);
            // Row k reads R̄_k/w_k − t ≥ 0; its multiplier ν_k satisfies Σ ν_k = 1 (stationarity
            // in t), and ν_k is fact 7's λ_k.
            let mut lambda: Vec<f64> = (0..k_count).map(|k| sol.z[first_rate_row + k].max(0.0)).collect();
            let sum: f64 = lambda.iter().sum();
            if sum > 0.0 && sum.is_finite() {
                lambda.iter_mut().for_each(|l| *l /= sum);
            } else {
                lambda = vec![1.0 / k_count as f64; k_count];
            }
            Some((fractions, lambda))
        }
        // The LP is feasible (`base`, or the proportional split) and bounded (t ≤ max F / w),
        // so these mean numerical trouble; the callers fall back to a feasible schedule.
        ConicStatus::Infeasible | ConicStatus::Unbounded | ConicStatus::Failed(_) => None,
    }
}

fn max_min(weights: &[f64], values: &[Vec<f64>], budget: &Budget) -> Schedule {
    let k_count = values.len();
    let slots = values.first().map_or(0, Vec::len);
    let finish = |mut fractions: Vec<Vec<f64>>, lambda: Vec<f64>| {
        normalise_rows(&mut fractions, 0);
        let rates = device_rates(values, &fractions);
        Schedule { value: objective_value(Objective::MaxMin, weights, &rates), fractions, lambda }
    };
    if k_count == 1 {
        return finish(vec![vec![1.0]; slots], vec![1.0]);
    }
    let base = proportional(weights, slots);
    let all: Vec<usize> = (0..slots).collect();
    match max_min_lp(weights, values, &base, &all, budget) {
        Some((fractions, lambda)) => {
            let lp_schedule = finish(fractions, lambda.clone());
            // The interior-point answer is the centre of the optimal face: where slots tie (a
            // hover, or a symmetric layout) every device gets a share of every slot. A schedule
            // that serves one device per slot in runs is as good and gives the trajectory step
            // something to climb (a slot given wholly to k pulls toward k).
            let purified = purify(values, &lp_schedule.fractions);
            let purified = finish(purified, lambda.clone());
            let lp_schedule = if purified.value >= lp_schedule.value { purified } else { lp_schedule };
            // A reduced-accuracy answer must still beat the always-feasible proportional split.
            let fallback = finish(base, lambda);
            if lp_schedule.value >= fallback.value {
                lp_schedule
            } else {
                fallback
            }
        }
        None => finish(base, vec![1.0 / k_count as f64; k_count]),
    }
}

/// The best `max_min` schedule that agrees with `base` outside the slots `free`, with its dual
/// point: the restricted LP of [`max_min_lp`]. Its value `V_R(q)` lies between the fixed-schedule
/// value of `base` and fact 7's optimum `V(q)`, so it is a true objective value. If `base` is
/// optimal for other values `F⁰` and `free` holds the slots `base` shares between devices,
/// then near `F⁰` the optimal basis keeps the other slots whole and `V_R = V`. `None` when
/// Clarabel gives no usable answer or its schedule is worth less than `base` itself.
pub fn restricted_max_min(weights: &[f64], values: &[Vec<f64>], base: &[Vec<f64>], free: &[usize], budget: &Budget) -> Option<Schedule> {
    let (fractions, lambda) = max_min_lp(weights, values, base, free, budget)?;
    let value = objective_value(Objective::MaxMin, weights, &device_rates(values, &fractions));
    let at_base = objective_value(Objective::MaxMin, weights, &device_rates(values, base));
    (value >= at_base).then_some(Schedule { fractions, value, lambda })
}

/// The weak-duality bound on [`restricted_max_min`]'s value for a dual point `λ` (simplex):
///
/// ```text
///   V_R ≤ (1/S) [ Σ_k (λ_k/w_k) Σ_{s∉free} base[s][k] F[k][s]  +  Σ_{s∈free} max_k (λ_k/w_k) F[k][s] ]
/// ```
///
/// (the LP's Lagrangian maximised over the free rows; every `λ` gives a bound). With the
/// previous LP's `λ` it is tight to first order, so a trial whose bound is already below the
/// value to beat is rejected without solving the LP. `O(KS)`.
pub fn restricted_dual_bound(weights: &[f64], values: &[Vec<f64>], base: &[Vec<f64>], free: &[usize], lambda: &[f64]) -> f64 {
    let k_count = values.len();
    let slots = values.first().map_or(0, Vec::len);
    let mut is_free = vec![false; slots];
    free.iter().for_each(|&s| is_free[s] = true);
    let scale: Vec<f64> = (0..k_count).map(|k| lambda[k] / weights[k]).collect();
    let mut total = 0.0;
    for s in 0..slots {
        if is_free[s] {
            total += (0..k_count).map(|k| scale[k] * values[k][s]).fold(0.0, f64::max);
        } else {
            total += (0..k_count).map(|k| scale[k] * base[s][k] * values[k][s]).sum::<f64>();
        }
    }
    total / slots.max(1) as f64
}

/// An optimal schedule with as few shared slots as possible, from any optimal `fractions`:
/// each device is owed what it gets there, `need_k = Σ_s a[s][k] F[k][s]`; slots are dealt out
/// in order, each to the device of its support (the devices with `a[s][k] > 0`, so that no
/// slot goes where it is worth less) that served the previous slot while it is still owed,
/// else to the one owed most relative to its need. A slot is split only where a device's need
/// runs out inside it. The caller keeps the result only if it is worth as much as the input.
fn purify(values: &[Vec<f64>], fractions: &[Vec<f64>]) -> Vec<Vec<f64>> {
    let k_count = values.len();
    let mut need: Vec<f64> = (0..k_count).map(|k| fractions.iter().zip(&values[k]).map(|(a, f)| a[k] * f).sum()).collect();
    let total = need.clone();
    let mut out = vec![vec![0.0; k_count]; fractions.len()];
    let mut previous: Option<usize> = None;
    for (s, row) in fractions.iter().enumerate() {
        let support: Vec<usize> = (0..k_count).filter(|&k| row[k] > 1e-9).collect();
        let mut left = 1.0;
        while left > 1e-15 {
            let owed = |k: usize| need[k] > 1e-15 * total[k].max(1e-300);
            let pick = previous.filter(|&k| support.contains(&k) && owed(k)).or_else(|| {
                support.iter().copied().filter(|&k| owed(k)).max_by(|&a, &b| (need[a] / total[a]).total_cmp(&(need[b] / total[b])))
            });
            let Some(k) = pick else {
                // Every supported device has what it is owed: the rest goes by the LP's split.
                let rest: f64 = support.iter().map(|&k| row[k]).sum();
                for &k in &support {
                    out[s][k] += left * row[k] / rest.max(1e-300);
                }
                break;
            };
            let f = values[k][s];
            let share = if f > 0.0 { (need[k] / f).min(left) } else { left };
            out[s][k] += share;
            need[k] -= share * f;
            left -= share;
            previous = Some(k);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two devices, two slots: device 0 is worth 4 in slot 0 and 1 in slot 1, device 1 the
    /// reverse; equal weights. The fair schedule gives each its good slot: R̄ = (2, 2).
    #[test]
    fn max_min_gives_each_device_its_good_slot() {
        let values = vec![vec![4.0, 1.0], vec![1.0, 4.0]];
        let s = optimal(Objective::MaxMin, &[1.0, 1.0], &values, &Budget::seconds(10.0));
        assert!((s.value - 2.0).abs() < 1e-7, "{s:?}");
        assert!((s.fractions[0][0] - 1.0).abs() < 1e-6 && (s.fractions[1][1] - 1.0).abs() < 1e-6, "{s:?}");
        assert!((s.lambda[0] - 0.5).abs() < 1e-6, "{s:?}");
    }

    /// The dual bound is above the restricted LP's value for every `λ` tried, and meets it at
    /// the LP's own `λ` (to the LP's accuracy): three devices, four slots, two of them free.
    #[test]
    fn restricted_dual_bound_is_above_the_restricted_value_and_tight_at_its_lambda() {
        let values = vec![vec![4.0, 1.0, 2.0, 3.0], vec![1.0, 4.0, 2.5, 0.5], vec![2.0, 2.0, 3.0, 1.0]];
        let weights = [1.0, 2.0, 0.5];
        let base = proportional(&weights, 4);
        let free = [1, 2];
        let r = restricted_max_min(&weights, &values, &base, &free, &Budget::seconds(10.0)).expect("the LP solves");
        let at_own = restricted_dual_bound(&weights, &values, &base, &free, &r.lambda);
        assert!(at_own >= r.value - 1e-7 && at_own <= r.value + 1e-6, "{at_own} vs {}", r.value);
        for lambda in [[1.0, 0.0, 0.0], [0.2, 0.5, 0.3], [0.0, 0.0, 1.0], [1.0 / 3.0; 3]] {
            let b = restricted_dual_bound(&weights, &values, &base, &free, &lambda);
            assert!(b >= r.value - 1e-7, "λ = {lambda:?}: {b} < {}", r.value);
        }
        // Every slot fixed: the bound at the rates' own minimiser is the fixed value.
        let fixed = objective_value(Objective::MaxMin, &weights, &device_rates(&values, &base));
        let rates = device_rates(&values, &base);
        let worst = (0..3).min_by(|&a, &b| (rates[a] / weights[a]).total_cmp(&(rates[b] / weights[b]))).unwrap();
        let mut point = [0.0; 3];
        point[worst] = 1.0;
        assert!((restricted_dual_bound(&weights, &values, &base, &[], &point) - fixed).abs() < 1e-12);
    }

    #[test]
    fn weighted_sum_picks_the_weighted_best_and_the_lowest_index_on_ties() {
        let values = vec![vec![2.0, 1.0, 3.0], vec![1.0, 2.0, 1.5]];
        let s = optimal(Objective::WeightedSum, &[1.0, 2.0], &values, &Budget::seconds(10.0));
        assert_eq!(s.fractions, vec![vec![1.0, 0.0], vec![0.0, 1.0], vec![1.0, 0.0]]);
        assert!((s.value - (2.0 + 4.0 + 3.0) / 3.0).abs() < 1e-12);
    }
}
