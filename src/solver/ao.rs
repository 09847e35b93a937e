//! `ao`: the paper's Algorithm 1 (placeholder: exact beams on the projected line).

use crate::channel::ChannelField;
use crate::model::Point2;

use super::region::FeasibleRegion;
use super::{Control, IterationRecord, Observer, Solution, Status};

pub fn run(
    field: &ChannelField<'_>,
    _region: &FeasibleRegion,
    line: Vec<Point2>,
    control: &Control,
    observer: &mut dyn Observer,
) -> (Status, Vec<IterationRecord>, Solution) {
    super::baselines::fixed(field, line, control, observer)
}
