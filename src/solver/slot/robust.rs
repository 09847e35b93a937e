//! One stream against discs and passive eavesdroppers (MODEL.md §9): the robust arc is the
//! slot value the ascents climb; fact 9's exchange-SDR refines each slot at the final
//! trajectory and bounds it.

use crate::channel::ChannelField;
use crate::model::Point2;

use super::{BeamRule, Nominal, SlotOutcome, SlotProblem, Transmission};
use crate::solver::iterate::Control;
use crate::solver::robust::{self, arc, WorstCase};

/// The robust slot of one device's system; its global searches run on `nominal`.
pub struct Robust<'f, 'a> {
    field: &'f ChannelField<'a>,
    rule: BeamRule,
    nominal: Nominal<'f, 'a>,
}

impl<'f, 'a> Robust<'f, 'a> {
    /// `plain`: the same system at the estimates alone (fact 11's bound, the starts).
    pub fn new(field: &'f ChannelField<'a>, plain: &'f ChannelField<'a>, rule: BeamRule) -> Self {
        Robust { field, rule, nominal: Nominal::new(plain, rule) }
    }
}

impl SlotProblem for Robust<'_, '_> {
    fn field(&self) -> &ChannelField<'_> {
        self.field
    }

    fn value(&self, s: usize, q: Point2) -> Option<f64> {
        arc::arc_beam(self.field, self.rule, s, q).map(|b| b.value_bps_hz)
    }

    fn transmission(&self, s: usize, q: Point2) -> Option<Transmission> {
        arc::arc_beam(self.field, self.rule, s, q).map(|b| Transmission::beam(b.w))
    }

    fn evaluate(&self, s: usize, q: Point2, tx: &Transmission) -> f64 {
        robust::beam_value(self.field, s, q, &tx.beam).unwrap_or(f64::NEG_INFINITY)
    }

    fn nominal(&self) -> &dyn SlotProblem {
        &self.nominal
    }

    fn certifies(&self) -> bool {
        true
    }

    fn convex_feasibility(&self) -> bool {
        false
    }

    fn diagnose(&self, region: &crate::solver::region::FeasibleRegion, control: &Control) -> crate::solver::Infeasibility {
        robust::diagnose(self.field, region, control)
    }

    fn finish_slot(&self, s: usize, q: Point2, incumbent: &Transmission, neighbours: &[&Transmission], keep: bool, control: &Control) -> SlotOutcome {
        robust::final_slot(self.field, s, q, incumbent, neighbours, keep, control)
    }

    fn worst_case(&self, s: usize, q: Point2, tx: &Transmission) -> Option<WorstCase> {
        Some(robust::worst_case(self.field, s, q, &tx.beam))
    }
}
