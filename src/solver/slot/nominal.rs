//! One stream, every position known: fact 3's exact beam (or the `mrt` rule) per slot.

use crate::channel::ChannelField;
use crate::model::Point2;

use super::{BeamRule, SlotOutcome, SlotProblem, Transmission};
use crate::solver::beam::{arc_beam, ArcGeometry, ArcOptimum, BeamCoefficients};
use crate::solver::iterate::Control;
use crate::solver::sca;

/// Fact 3 (or the `mrt` rule) on one device's channels.
pub struct Nominal<'f, 'a> {
    field: &'f ChannelField<'a>,
    rule: BeamRule,
}

impl<'f, 'a> Nominal<'f, 'a> {
    pub fn new(field: &'f ChannelField<'a>, rule: BeamRule) -> Self {
        Nominal { field, rule }
    }
}

/// The arc invariants and coefficients of slot `s` at `q`, from [`ChannelField::gains`]:
/// O(1) per point for LoS (a Dirichlet kernel), O(N) without allocation for Rician.
pub fn slot_arc(field: &ChannelField<'_>, s: usize, q: Point2) -> (ArcGeometry, BeamCoefficients) {
    let sys = field.sys;
    let g = field.gains(s, q);
    let rho2 = if g.he2 > 0.0 { g.cross.norm_sqr() / g.he2 } else { 0.0 };
    let geo = ArcGeometry { eve_gain_max: g.he2, rho_abs: rho2.sqrt(), nu: (g.hd2 - rho2).max(0.0).sqrt() };
    let a = sys.ref_gain * g.dist_device_m.powf(-sys.kappa) / sys.noise_device_w;
    let b = sys.ref_gain * g.dist_target_m.powf(-sys.kappa) / sys.noise_eve_w;
    let c = field.sensing_threshold(g.dist_target_m, g.cos_target, g.hr2);
    (geo, BeamCoefficients { a, b, c, power_w: sys.power_w })
}

impl SlotProblem for Nominal<'_, '_> {
    fn field(&self) -> &ChannelField<'_> {
        self.field
    }

    fn value(&self, s: usize, q: Point2) -> Option<f64> {
        let (g, k) = slot_arc(self.field, s, q);
        match self.rule.optimum(&g, &k) {
            ArcOptimum::Feasible { value_bps_hz, .. } => Some(value_bps_hz),
            ArcOptimum::Infeasible { .. } => None,
        }
    }

    fn transmission(&self, s: usize, q: Point2) -> Option<Transmission> {
        let ch = self.field.at(s, q);
        let g = ArcGeometry::new(&ch.h_d, &ch.h_e);
        let k = BeamCoefficients { a: ch.a, b: ch.b, c: ch.c, power_w: self.field.sys.power_w };
        match self.rule.optimum(&g, &k) {
            ArcOptimum::Feasible { tau, .. } => Some(Transmission::beam(arc_beam(&ch.h_d, &ch.h_e, tau, k.power_w))),
            ArcOptimum::Infeasible { .. } => None,
        }
    }

    fn evaluate(&self, s: usize, q: Point2, tx: &Transmission) -> f64 {
        sca::slot_value(&self.field.at(s, q), &tx.beam)
    }

    fn nominal(&self) -> &dyn SlotProblem {
        self
    }

    fn sca_applies(&self) -> bool {
        true
    }

    /// Fact 16: a CRB threshold grows as `1/sin²θ`, which moves with the UAV, so where it can
    /// be met is no longer fact 5's disc (the region's disc, at `sin²θ = 1`, contains it).
    fn convex_feasibility(&self) -> bool {
        !self.field.sys.angle_crb_limited
    }

    fn finish_slot(&self, _s: usize, _q: Point2, incumbent: &Transmission, _neighbours: &[&Transmission], _keep: bool, _control: &Control) -> SlotOutcome {
        SlotOutcome { tx: incumbent.clone(), finished: true, bound_bps_hz: None, points: 0 }
    }

    fn worst_case(&self, _s: usize, _q: Point2, _tx: &Transmission) -> Option<crate::solver::robust::WorstCase> {
        None
    }
}
