//! From a solution (trajectory and transmissions) to the result document: the per-slot
//! problem's final stage, then every metric computed again from the positions and the
//! transmissions.

use crate::channel::{CVec, ChannelField};
use crate::model::Objective;

use super::metrics::{self, Metrics};
use super::robust::{self, WorstCase};
use super::slot::{SlotOutcome, SlotProblem, Transmission};
use super::{multi, receive, schedule};
use super::{BeamBounds, BoundInfo, Control, IterationRecord, ReportOptions, RobustInfo, SensingStreams, SlotChannels, Solution, SolveResult, Status, TransmitBeamformers};
use crate::model::units::w_to_dbm;
use crate::model::Point2;
use super::result::to_pairs;

/// The result of a solution on one device's per-slot `problem`: its final stage per slot (a
/// better transmission and the slot's bound where it has one), then every metric from the
/// positions and the transmissions, at the estimates and, where the problem has discs, the
/// worst case over them (MODEL.md §9, with the estimates' metrics under `metrics.nominal`).
pub(crate) fn finish(
    problem: &dyn SlotProblem,
    control: &Control,
    status: Status,
    history: Vec<IterationRecord>,
    solution: Solution,
    bound: Option<BoundInfo>,
    options: ReportOptions,
) -> SolveResult {
    let sys = problem.field().sys;
    let traj = solution.trajectory_m.clone();
    let solved = status != Status::Infeasible;
    let keep = sys.algorithm == crate::model::Algorithm::Mrt;
    let outcomes: Vec<SlotOutcome> = if solved && problem.certifies() {
        super::parallel_map(traj.len(), control.threads, |s| {
            let neighbours = neighbours(&solution.transmit, s, |t| t);
            problem.finish_slot(s, traj[s], &solution.transmit[s], &neighbours, keep, control)
        })
    } else {
        solution.transmit.iter().map(unchanged).collect()
    };
    let status = after_final_stage(status, &outcomes, control);
    let transmit: Vec<Transmission> = outcomes.iter().map(|o| o.tx.clone()).collect();
    let worst: Option<Vec<WorstCase>> = traj.iter().enumerate().map(|(s, &q)| problem.worst_case(s, q, &transmit[s])).collect();
    let mut r = nominal_result(problem.nominal().field(), control, status, history, Solution { trajectory_m: traj, transmit }, bound, options);
    if solved && problem.certifies() {
        r.beam_bounds_bps_hz = Some(BeamBounds::PerSlot(outcomes.iter().map(|o| o.bound_bps_hz).collect()));
    }
    if let Some(worst) = worst {
        let mut metrics = robust::robust_metrics(&worst);
        annotate(&mut metrics.per_slot, problem.field(), &r.trajectory_m, &outcomes.iter().map(|o| o.tx.clone()).collect::<Vec<_>>());
        make_robust(&mut r, sys, metrics, &outcomes);
    }
    if solved && problem.certifies() {
        let secrecy = r.metrics.per_slot.secrecy_rate_bps_hz.clone();
        r.metrics.per_slot.bound_gap_bps_hz = Some(outcomes.iter().zip(&secrecy).map(|(o, v)| o.bound_bps_hz.map(|b| b - v)).collect());
        let short = (0..secrecy.len()).filter(|&s| outcomes[s].bound_bps_hz.is_some_and(|b| short_of(b, secrecy[s]))).collect();
        if !keep {
            certify(&mut r, short);
        }
    }
    r
}

/// A slot's share of its bound that the final stage must reach to count as certified.
pub const CERTIFIED_SHARE: f64 = 0.99;

/// A design of value `v` (bps/Hz, `[·]⁺`) more than 1% below its bound `b` (and not by
/// rounding alone).
fn short_of(b: f64, v: f64) -> bool {
    v < CERTIFIED_SHARE * b - 1e-9
}

/// Name the 0-based `short` slots in `r` (1-based, as `infeasibility` does); a converged result
/// with any is `uncertified`. Not for `mrt`, whose beams maximise the device gain alone and so
/// stay below a secrecy bound by design (its gaps are still reported).
fn certify(r: &mut SolveResult, short: Vec<usize>) {
    if short.is_empty() {
        return;
    }
    if r.status == Status::Converged {
        r.status = Status::Uncertified;
    }
    r.uncertified_slots = Some(short.into_iter().map(|s| s + 1).collect());
}

/// The multi-device result (MODEL.md §8): each sub-slot's final stage exactly as one device's
/// slot; where that stage ran, the schedule again on the final values (the LP's optimum is at
/// least the ascent's schedule on them, which stays feasible); every metric per device, the
/// worst case where the problems have discs (§9).
pub(crate) fn finish_devices(
    dev: &multi::Devices<'_>,
    control: &Control,
    status: Status,
    history: Vec<IterationRecord>,
    solution: multi::MultiSolution,
    bound: Option<multi::MultiBound>,
    options: ReportOptions,
) -> SolveResult {
    let sys = dev.sys();
    let k_count = dev.count();
    let traj = solution.trajectory_m.clone();
    let slots = traj.len();
    let solved = status != Status::Infeasible;
    let keep = sys.algorithm == crate::model::Algorithm::Mrt;
    let staged = solved && dev.problems[0].certifies();
    let outcomes: Vec<SlotOutcome> = if staged {
        super::parallel_map(slots * k_count, control.threads, |i| {
            let (s, k) = (i / k_count, i % k_count);
            let neighbours = neighbours(&solution.transmit, s, |t| &t[k]);
            dev.problems[k].finish_slot(s, traj[s], &solution.transmit[s][k], &neighbours, keep, control)
        })
    } else {
        solution.transmit.iter().flatten().map(unchanged).collect()
    };
    let status = after_final_stage(status, &outcomes, control);
    let transmit: Vec<Vec<Transmission>> = (0..slots).map(|s| (0..k_count).map(|k| outcomes[s * k_count + k].tx.clone()).collect()).collect();
    let worst: Option<Vec<Vec<WorstCase>>> = (0..k_count)
        .map(|k| traj.iter().enumerate().map(|(s, &q)| dev.problems[k].worst_case(s, q, &transmit[s][k])).collect::<Option<Vec<WorstCase>>>())
        .collect();
    let mut schedule = solution.schedule;
    // The sub-slots' final values (each device's rate as if it had the whole slot).
    let values: Vec<Vec<f64>> = if staged {
        match &worst {
            Some(worst) => worst.iter().map(|wk| wk.iter().map(WorstCase::secrecy_bps_hz).collect()).collect(),
            None => (0..k_count).map(|k| traj.iter().enumerate().map(|(s, &q)| dev.problems[k].evaluate(s, q, &transmit[s][k]).max(0.0)).collect()).collect(),
        }
    } else {
        Vec::new()
    };
    if staged {
        let again = dev.schedule(&values, control);
        let kept = schedule::objective_value(sys.objective, &dev.weights, &schedule::device_rates(&values, &schedule.fractions));
        if again.value >= kept {
            schedule = again;
        }
    }
    let fractions = schedule.fractions.clone();
    let design = multi::MultiSolution { trajectory_m: traj, schedule, transmit };
    let mut r = nominal_devices_result(&dev.nominal(), control, status, history, design, bound, options);
    if staged {
        r.beam_bounds_bps_hz =
            Some(BeamBounds::PerSubSlot((0..slots).map(|s| (0..k_count).map(|k| outcomes[s * k_count + k].bound_bps_hz).collect()).collect()));
    }
    if let Some(worst) = worst {
        let per_device: Vec<Metrics> = worst
            .iter()
            .enumerate()
            .map(|(k, wk)| {
                let mut m = robust::robust_metrics(wk);
                let txs: Vec<Transmission> = (0..slots).map(|s| outcomes[s * k_count + k].tx.clone()).collect();
                annotate(&mut m.per_slot, dev.field(k), &r.trajectory_m, &txs);
                m
            })
            .collect();
        let mut metrics = device_metrics(sys.objective, &dev.weights, &per_device, &fractions);
        // A slot's worst point is its largest sub-slot's (each device's is in `per_device`).
        metrics.per_slot.worst_eve = Some(
            (0..slots)
                .map(|s| {
                    let k = (0..k_count).max_by(|&a, &b| fractions[s][a].total_cmp(&fractions[s][b])).unwrap_or(0);
                    metrics::WorstEve { eve: worst[k][s].worst_eve.listener, position_m: worst[k][s].worst_eve.p }
                })
                .collect(),
        );
        make_robust(&mut r, sys, metrics, &outcomes);
    }
    if staged {
        // Per device, its sub-slot's own rate against the sub-slot's bound; a slot is short where
        // a sub-slot with a share of it is (an empty sub-slot's beam only has to sense).
        let bound = |s: usize, k: usize| outcomes[s * k_count + k].bound_bps_hz;
        if let Some(per_device) = r.metrics.per_device.as_mut() {
            for (k, d) in per_device.iter_mut().enumerate() {
                d.per_slot.bound_gap_bps_hz = Some((0..slots).map(|s| bound(s, k).map(|b| b - values[k][s])).collect());
            }
        }
        let short = (0..slots)
            .filter(|&s| (0..k_count).any(|k| fractions[s][k] > USED_SHARE && bound(s, k).is_some_and(|b| short_of(b, values[k][s]))))
            .collect();
        if !keep {
            certify(&mut r, short);
        }
    }
    r
}

/// A sub-slot with more than this share of its slot is used.
const USED_SHARE: f64 = 1e-6;

/// The columns every result adds to its per-slot metrics: the secrecy capacity at each
/// position (fact 12, the smallest over `field`'s Eves), the angle's root CRB (§11) and, with
/// the stream, its power.
fn annotate(per_slot: &mut metrics::PerSlot, field: &ChannelField<'_>, traj: &[Point2], transmit: &[Transmission]) {
    per_slot.secrecy_capacity_bps_hz = Some(traj.iter().enumerate().map(|(s, &q)| super::slot::stream_capacity_at(field, s, q)).collect());
    per_slot.angle_crb_deg = Some(traj.iter().zip(transmit).enumerate().map(|(s, (&q, tx))| super::crb::worst_angle_crb_deg(field, s, q, tx)).collect());
    if field.sys.sensing_stream {
        per_slot.sensing_stream_power_dbm =
            Some(transmit.iter().map(|t| t.stream_power_w()).map(|p| (p > 0.0).then(|| w_to_dbm(p))).collect());
    }
}

/// Stream vectors as `[re, im]` lists.
fn stream_pairs(tx: &Transmission) -> Vec<Vec<[f64; 2]>> {
    tx.stream.iter().map(to_pairs).collect()
}

/// The transmissions of the slots beside slot `s` (`pick` takes one from a slot's entry).
fn neighbours<'t, T>(all: &'t [T], s: usize, pick: impl Fn(&'t T) -> &'t Transmission) -> Vec<&'t Transmission> {
    [s.checked_sub(1), Some(s + 1)].into_iter().flatten().filter_map(|i| all.get(i)).map(pick).collect()
}

/// A slot the final stage leaves as it is.
fn unchanged(tx: &Transmission) -> SlotOutcome {
    SlotOutcome { tx: tx.clone(), finished: true, bound_bps_hz: None, points: 0 }
}

/// The status of a result whose final stage the deadline cut: slots without their final
/// transmission and bound are not the algorithm's converged answer, so it is `time_limit`, as a
/// cut ascent's.
fn after_final_stage(status: Status, outcomes: &[SlotOutcome], control: &Control) -> Status {
    let cut = control.out_of_time() && outcomes.iter().any(|o| !o.finished);
    if cut && matches!(status, Status::Converged | Status::MaxIterations) {
        Status::TimeLimit
    } else {
        status
    }
}

/// Turn the result `r` at the estimates into the robust one: `metrics` (the worst case) in
/// front with the estimates' under `metrics.nominal`, the gap to the bound recomputed, and what
/// the design holds against.
fn make_robust(r: &mut SolveResult, sys: &crate::model::System, metrics: Metrics, outcomes: &[SlotOutcome]) {
    let nominal = std::mem::replace(&mut r.metrics, metrics);
    r.metrics.nominal = Some(Box::new(nominal));
    r.gap_bps_hz = r.upper_bound_bps_hz.map(|u| u - r.metrics.objective_bps_hz);
    r.robust = Some(RobustInfo {
        target_uncertainty_m: sys.listeners[0].radius_m,
        eavesdroppers: sys.listeners.len() - 1,
        exchange_points: outcomes.iter().map(|o| o.points).sum(),
    });
}

/// The result with every metric at the estimates (MODEL.md §6): the metrics of `field`'s system.
pub(crate) fn nominal_result(
    field: &ChannelField<'_>,
    control: &Control,
    status: Status,
    history: Vec<IterationRecord>,
    solution: Solution,
    bound: Option<BoundInfo>,
    options: ReportOptions,
) -> SolveResult {
    let sys = field.sys;
    let channels: Vec<_> =
        solution.trajectory_m.iter().enumerate().map(|(s, &q)| field.at(s, q)).collect();
    let receive: Vec<CVec> = channels.iter().map(|ch| receive::mrc(&ch.h_r)).collect();
    let mut metrics = metrics::evaluate(sys, &channels, &solution.transmit, &receive);
    annotate(&mut metrics.per_slot, field, &solution.trajectory_m, &solution.transmit);
    let upper = bound.as_ref().map(|b| metrics::average_secrecy(&b.per_slot_bps_hz));
    SolveResult {
        status,
        algorithm: sys.algorithm,
        beamforming: sys.beamforming,
        altitude_m: sys.altitude_m,
        objective: None,
        schedule: None,
        transmit_beamformers: TransmitBeamformers::PerSlot(solution.transmit.iter().map(|t| to_pairs(&t.beam)).collect()),
        sensing_streams: sys.sensing_stream.then(|| SensingStreams::PerSlot(solution.transmit.iter().map(stream_pairs).collect())),
        receive_beamformers: receive.iter().map(to_pairs).collect(),
        gap_bps_hz: upper.map(|u| u - metrics.avg_secrecy_rate_bps_hz),
        upper_bound_bps_hz: upper,
        bound,
        iterations: history.len().saturating_sub(1),
        convergence: history,
        infeasibility: None,
        beam_bounds_bps_hz: None,
        uncertified_slots: None,
        robust: None,
        channels: options.include_channels.then(|| {
            channels
                .iter()
                .map(|ch| SlotChannels { h_d: to_pairs(&ch.h_d), h_e: to_pairs(&ch.h_e), h_r: to_pairs(&ch.h_r), h_d_devices: None })
                .collect()
        }),
        trajectory_m: solution.trajectory_m,
        metrics,
        solve_ms: control.elapsed_ms(),
    }
}

/// The multi-device result of MODEL.md §8 at the estimates, every metric computed from the
/// trajectory, the schedule and the beams.
pub(crate) fn nominal_devices_result(
    dev: &multi::Devices<'_>,
    control: &Control,
    status: Status,
    history: Vec<IterationRecord>,
    solution: multi::MultiSolution,
    bound: Option<multi::MultiBound>,
    options: ReportOptions,
) -> SolveResult {
    let sys = dev.sys();
    let k_count = dev.count();
    let traj = &solution.trajectory_m;
    let fractions = &solution.schedule.fractions;
    let channels: Vec<Vec<crate::channel::SlotChannel>> =
        (0..dev.count()).map(|k| traj.iter().enumerate().map(|(s, &q)| dev.field(k).at(s, q)).collect()).collect();
    // The receive side sees the target only: the same MRC beam for every sub-slot.
    let receive: Vec<CVec> = channels[0].iter().map(|ch| receive::mrc(&ch.h_r)).collect();
    let per_device_metrics: Vec<metrics::Metrics> = (0..k_count)
        .map(|k| {
            let beams: Vec<Transmission> = solution.transmit.iter().map(|w| w[k].clone()).collect();
            let mut m = metrics::evaluate(dev.field(k).sys, &channels[k], &beams, &receive);
            annotate(&mut m.per_slot, dev.field(k), traj, &beams);
            m
        })
        .collect();
    let slots = traj.len();
    let metrics = device_metrics(sys.objective, &dev.weights, &per_device_metrics, fractions);
    let objective = metrics.objective_bps_hz;
    let upper = bound.as_ref().map(|b| b.value_bps_hz);
    SolveResult {
        status,
        algorithm: sys.algorithm,
        beamforming: sys.beamforming,
        altitude_m: sys.altitude_m,
        objective: Some(sys.objective),
        schedule: Some(fractions.clone()),
        transmit_beamformers: TransmitBeamformers::PerSubSlot(
            solution.transmit.iter().map(|ws| ws.iter().map(|t| to_pairs(&t.beam)).collect()).collect(),
        ),
        sensing_streams: sys.sensing_stream.then(|| SensingStreams::PerSubSlot(solution.transmit.iter().map(|ws| ws.iter().map(stream_pairs).collect()).collect())),
        receive_beamformers: receive.iter().map(to_pairs).collect(),
        gap_bps_hz: upper.map(|u| u - objective),
        upper_bound_bps_hz: upper,
        bound: bound.map(|b| BoundInfo {
            grid_spacing_m: b.grid_spacing_m,
            grid_points: b.grid_points,
            searches: b.searches,
            per_slot_bps_hz: b.per_slot_bps_hz,
            per_device_slot_bps_hz: Some(b.per_device_slot_bps_hz),
        }),
        iterations: history.len().saturating_sub(1),
        convergence: history,
        infeasibility: None,
        beam_bounds_bps_hz: None,
        uncertified_slots: None,
        robust: None,
        channels: options.include_channels.then(|| {
            (0..slots)
                .map(|s| SlotChannels {
                    h_d: to_pairs(&channels[0][s].h_d),
                    h_e: to_pairs(&channels[0][s].h_e),
                    h_r: to_pairs(&channels[0][s].h_r),
                    h_d_devices: Some(channels.iter().map(|c| to_pairs(&c[s].h_d)).collect()),
                })
                .collect()
        }),
        trajectory_m: solution.trajectory_m,
        metrics,
        solve_ms: control.elapsed_ms(),
    }
}

/// The metrics of several devices (MODEL.md §8) from each device's per-slot metrics
/// (`per_device[k]`: device `k`'s sub-slot beams as if each had the whole slot) and the
/// schedule: a device's secrecy in slot `s` is `a[k,s]` times its rate, and a slot's sensing is
/// the worst of its sub-slots' (every sub-slot's beam must sense, even an empty one's).
pub(crate) fn device_metrics(objective: Objective, weights: &[f64], per_device: &[metrics::Metrics], fractions: &[Vec<f64>]) -> metrics::Metrics {
    let slots = fractions.len();
    let devices: Vec<metrics::DeviceMetrics> = per_device
        .iter()
        .enumerate()
        .map(|(k, m)| {
            let secrecy: Vec<f64> = (0..slots).map(|s| fractions[s][k] * m.per_slot.secrecy_rate_bps_hz[s]).collect();
            metrics::DeviceMetrics {
                avg_secrecy_rate_bps_hz: secrecy.iter().sum::<f64>() / slots.max(1) as f64,
                per_slot: metrics::PerSlot { secrecy_rate_bps_hz: secrecy, ..m.per_slot.clone() },
            }
        })
        .collect();
    let rates: Vec<f64> = devices.iter().map(|d| d.avg_secrecy_rate_bps_hz).collect();
    let slot_secrecy: Vec<f64> = (0..slots).map(|s| devices.iter().map(|d| d.per_slot.secrecy_rate_bps_hz[s]).sum()).collect();
    let slot_sensing: Vec<f64> =
        (0..slots).map(|s| per_device.iter().map(|m| m.per_slot.sensing_rate_bps_hz[s]).fold(f64::INFINITY, f64::min)).collect();
    metrics::Metrics {
        objective_bps_hz: schedule::objective_value(objective, weights, &rates),
        avg_secrecy_rate_bps_hz: rates.iter().sum(),
        min_sensing_rate_bps_hz: slot_sensing.iter().copied().fold(f64::INFINITY, f64::min),
        min_device_secrecy_rate_bps_hz: Some(rates.iter().copied().fold(f64::INFINITY, f64::min)),
        per_slot: metrics::PerSlot {
            secrecy_rate_bps_hz: slot_secrecy,
            sensing_rate_bps_hz: slot_sensing,
            ..metrics::PerSlot::default()
        },
        per_device: Some(devices),
        nominal: None,
    }
}
