//! The listeners of one slot seen from one UAV position, and the worst point of each disc for a
//! given beam (MODEL.md §9, the "dense search" of fact 9).
//!
//! With the UAV at `q` (altitude `H`) and a ground point `p`, the channel of a listener depends on
//! `p` only through the direction cosine `c(p) = (p.x − q.x)/d(p)` (the steering vector; the
//! slot's scatter is fixed) and its path loss only through the distance `d(p)`. On a level set
//! `c(p) = c₀` we have `d² = (dy² + H²)/(1 − c₀²)` with `dy = p.y − q.y`, so along it:
//!
//! * an Eve's SNR `b(d)·G(c₀)` is largest where `|dy|` is smallest: on the chord `p.y = q.y`
//!   through the disc, or, where the level set leaves the disc, on its boundary;
//! * the echo margin `|h(p)ᴴw|²/c(p) ∝ G(c₀)·||h_r(c₀)||²·d^{−2α}` is smallest at the largest `d`,
//!   which is on the boundary.
//!
//! So the worst Eve point of a disc lies on its boundary circle or on that chord, and the worst
//! sensing point on the boundary: two one-dimensional searches instead of a 2-D grid. Each is a
//! sampled curve refined around its sampled extrema. As a function of `ψ = 2πδc` the gain
//! `|h(ψ)ᴴw|²` is a trigonometric polynomial of degree `Nt − 1` (LoS and Rician alike: the scatter
//! adds a constant), so [`samples_for`] spaces the samples at most `π/(4(Nt−1))` apart in `ψ`
//! (eight per period of its fastest harmonic). By Bernstein's inequality a peak then shows in the
//! samples at no less than `1 − π²/128 ≈ 92%` of its height; every sampled local extremum that
//! could hide the worst point is refined by golden-section search.

use crate::channel::{geometry, CVec, ChannelField, C64};
use crate::model::Point2;

/// A ground point of a listener's disc (listener 0 is the UT, `j + 1` eavesdropper `j`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DiscPoint {
    pub listener: usize,
    pub p: Point2,
}

/// One listener's link toward one ground point, for a program: `h(p)` and its coefficient.
#[derive(Debug, Clone)]
pub struct PointLink {
    pub point: DiscPoint,
    /// Transmit-side channel toward `p`.
    pub h: CVec,
    /// Eve links: the SNR per unit `|hᴴw|²`, `b(p)` (1/W). Sensing links: the threshold `c(p)`
    /// on `|hᴴw|²` (W).
    pub coefficient: f64,
}

/// The listeners of slot `s` with the UAV at `q`.
#[derive(Clone, Copy)]
pub struct SlotListeners<'f, 'a> {
    pub field: &'f ChannelField<'a>,
    pub s: usize,
    pub q: Point2,
}

/// Samples of a disc's boundary at least (5°, the spacing MODEL.md §9's checks use, halved).
const MIN_CIRCLE_SAMPLES: usize = 144;
/// Samples of a chord at least.
const MIN_CHORD_SAMPLES: usize = 16;
/// Samples of one curve at most (a 1 km disc seen by 256 antennas needs about 4,000).
const MAX_SAMPLES: usize = 8192;
/// Sampled local extrema within this factor of the sampled best are refined: a hidden peak shows
/// at ≥ 92% of its height (module docs), so 0.8 leaves room for the path-loss factor.
const REFINE_RATIO: f64 = 0.8;
/// Golden-section steps per refinement (the bracket shrinks by 0.618 each: 1e-13 of a sample gap).
const GOLDEN_STEPS: usize = 64;
/// Sub-samples of the gap either side of a sampled local minimum that the ratio test would skip.
/// Bernstein bounds a peak's height from its samples, not a null's depth: a null between two
/// samples can be arbitrarily deep. Measured on a 5 m disc: a sampled dip of margin > 2.2 hid a
/// null of 0.0056 (the sampled best was 1.75).
const NULL_SCREEN: usize = 8;

/// `Σₙ e^{−jψn}·w_n = a(ψ)ᴴw` by a phasor recurrence, re-anchored every 32 terms.
fn steer_dot(psi: f64, w: &[C64]) -> C64 {
    let step = C64::from_polar(1.0, -psi);
    let mut ph = C64::from(1.0);
    let mut acc = C64::from(0.0);
    for (n, wn) in w.iter().enumerate() {
        if n % 32 == 0 && n > 0 {
            ph = C64::from_polar(1.0, -psi * n as f64);
        }
        acc += ph * wn;
        ph *= step;
    }
    acc
}

/// Samples a curve needs when `ψ` can change by up to `psi_span` along it.
fn samples_for(psi_span: f64, antennas: usize, floor: usize) -> usize {
    let spacing = std::f64::consts::PI / (4.0 * (antennas.max(2) - 1) as f64);
    ((psi_span / spacing).ceil() as usize + 1).clamp(floor, MAX_SAMPLES)
}

/// A transmission's beam and stream vectors, each prepared as a [`Probe`].
pub struct TxProbe<'w> {
    beam: Probe<'w>,
    stream: Vec<Probe<'w>>,
}

/// A beam prepared for fast evaluation toward many points.
pub struct Probe<'w> {
    w: &'w [C64],
    /// Per listener `gᴴw` (its scatter; 0 for LoS).
    scatter_dot: Vec<C64>,
}

impl<'f, 'a> SlotListeners<'f, 'a> {
    pub fn new(field: &'f ChannelField<'a>, s: usize, q: Point2) -> Self {
        SlotListeners { field, s, q }
    }

    fn two_pi_delta(&self) -> f64 {
        2.0 * std::f64::consts::PI * self.field.sys.spacing_wavelengths
    }

    /// The Rician weights `(√(K/(1+K)), √(1/(1+K)))` of listener `e` (`(1, 0)` for LoS).
    fn mix_weights(&self, e: usize) -> (f64, f64) {
        if self.field.listener_scatter(e, self.s).is_none() {
            return (1.0, 0.0);
        }
        let k = self.field.sys.listeners[e].rician_k;
        ((k / (1.0 + k)).sqrt(), (1.0 / (1.0 + k)).sqrt())
    }

    pub fn listener_count(&self) -> usize {
        self.field.sys.listeners.len()
    }

    pub fn estimate(&self, e: usize) -> Point2 {
        self.field.sys.listeners[e].position_m[self.s]
    }

    pub fn radius(&self, e: usize) -> f64 {
        self.field.sys.listeners[e].radius_m
    }

    /// Eve link of listener `e` toward `p`: `h(p)` and `b(p)`.
    pub fn eve_link(&self, e: usize, p: Point2) -> PointLink {
        let (h, d) = self.field.listener_channel(e, self.s, self.q, p);
        PointLink { point: DiscPoint { listener: e, p }, coefficient: self.field.listener_snr_per_gain(e, d), h }
    }

    /// Sensing link toward a point `p` of the UT's disc: the vector sensing bounds and `c(p)`.
    /// That is `h_e(p)` with MRC toward `p`, or where sensing is apart from the leak (an
    /// angle-CRB limit under Rician channels, MODEL.md fact 16) the LoS `a(p)` with `||b||² = Nr`.
    pub fn sensing_link(&self, p: Point2) -> PointLink {
        let sys = self.field.sys;
        let (d, cos) = geometry(self.q, p, sys.altitude_m);
        let (h, hr2) = if self.field.sensing_apart() {
            (crate::channel::steering(sys.tx_antennas, sys.spacing_wavelengths, cos), sys.rx_antennas as f64)
        } else {
            (self.field.listener_channel(0, self.s, self.q, p).0, self.field.echo_channel(self.s, self.q, p).norm_squared())
        };
        PointLink { point: DiscPoint { listener: 0, p }, coefficient: self.field.sensing_threshold(d, cos, hr2), h }
    }

    pub fn probe<'w>(&self, w: &'w CVec) -> Probe<'w> {
        let scatter_dot = (0..self.listener_count())
            .map(|e| self.field.listener_scatter(e, self.s).map_or(C64::from(0.0), |g| g.dotc(w)))
            .collect();
        Probe { w: w.as_slice(), scatter_dot }
    }

    /// `(|h_e(p)ᴴw|², d(p), c(p))` of listener `e` at `p` for the probed beam.
    fn gain(&self, probe: &Probe<'_>, e: usize, p: Point2) -> (f64, f64, f64) {
        let (d, c) = geometry(self.q, p, self.field.sys.altitude_m);
        let (alpha, beta) = self.mix_weights(e);
        let z = steer_dot(self.two_pi_delta() * c, probe.w) * alpha + probe.scatter_dot[e] * beta;
        (z.norm_sqr(), d, c)
    }

    /// Eve SNR `b(p)|h(p)ᴴw|²` of listener `e` at `p`.
    pub fn eve_snr(&self, probe: &Probe<'_>, e: usize, p: Point2) -> f64 {
        let (g, d, _) = self.gain(probe, e, p);
        g * self.field.listener_snr_per_gain(e, d)
    }

    /// Sensing margin `|h_s(p)ᴴw|² / c(p)` at `p` (≥ 1: sensing holds at `p`), `h_s` the vector
    /// of [`SlotListeners::sensing_link`].
    pub fn sensing_margin(&self, probe: &Probe<'_>, p: Point2) -> f64 {
        let (g, d, c) = self.sensing_gain(probe, p);
        g / self.sensing_threshold(d, c)
    }

    /// `(|h_s(p)ᴴw|², d(p), c(p))` for the probed beam: the UT's gain, or the LoS gain where
    /// sensing is apart from the leak.
    fn sensing_gain(&self, probe: &Probe<'_>, p: Point2) -> (f64, f64, f64) {
        if self.field.sensing_apart() {
            let (d, c) = geometry(self.q, p, self.field.sys.altitude_m);
            (steer_dot(self.two_pi_delta() * c, probe.w).norm_sqr(), d, c)
        } else {
            self.gain(probe, 0, p)
        }
    }

    /// The threshold `c(p)` on the sensing gain at distance `d` and direction cosine `c`.
    fn sensing_threshold(&self, d: f64, c: f64) -> f64 {
        let hr2 = if self.field.sensing_apart() { self.field.sys.rx_antennas as f64 } else { self.echo_gain(c) };
        self.field.sensing_threshold(d, c, hr2)
    }

    /// The echo SNR from `p` (MRC toward it) of a transmission: `|β(p)|²·||h_r(p)||²·h_e(p)ᴴR_x h_e(p)/σ_r²`,
    /// through the UT's own channels whatever sensing bounds.
    pub fn echo_snr(&self, probe: &TxProbe<'_>, p: Point2) -> f64 {
        self.echo_snr_of(&probe.beam, &probe.stream, p)
    }

    /// [`SlotListeners::echo_snr`] of a beam and its stream's vectors, each probed.
    pub fn echo_snr_of(&self, beam: &Probe<'_>, stream: &[Probe<'_>], p: Point2) -> f64 {
        let sys = self.field.sys;
        let (gw, d, c) = self.gain(beam, 0, p);
        let gr: f64 = stream.iter().map(|r| self.gain(r, 0, p).0).sum();
        sys.echo_path_gain(d) * self.echo_gain(c) * (gw + gr) / sys.noise_echo_w
    }

    /// A transmission with a sensing stream prepared for fast evaluation (MODEL.md §10).
    pub fn tx_probe<'w>(&self, tx: &'w crate::solver::slot::Transmission) -> TxProbe<'w> {
        TxProbe { beam: self.probe(&tx.beam), stream: tx.stream.iter().map(|r| self.probe(r)).collect() }
    }

    /// `(|h(p)ᴴw|², h(p)ᴴRh(p), d(p), c(p))` of listener `e` at `p`.
    fn tx_gain(&self, probe: &TxProbe<'_>, e: usize, p: Point2) -> (f64, f64, f64, f64) {
        let (gw, d, c) = self.gain(&probe.beam, e, p);
        let gr = probe.stream.iter().map(|r| self.gain(r, e, p).0).sum();
        (gw, gr, d, c)
    }

    /// Eve SINR `b(p)|h(p)ᴴw|² / (1 + b(p)·h(p)ᴴRh(p))` of listener `e` at `p`.
    pub fn eve_sinr(&self, probe: &TxProbe<'_>, e: usize, p: Point2) -> f64 {
        let (gw, gr, d, _) = self.tx_gain(probe, e, p);
        let b = self.field.listener_snr_per_gain(e, d);
        b * gw / (1.0 + b * gr)
    }

    /// Sensing margin `h_s(p)ᴴ(wwᴴ + R)h_s(p) / c(p)` at `p` (the receiver knows both streams).
    pub fn tx_sensing_margin(&self, probe: &TxProbe<'_>, p: Point2) -> f64 {
        let (gw, d, c) = self.sensing_gain(&probe.beam, p);
        let gr: f64 = probe.stream.iter().map(|r| self.sensing_gain(r, p).0).sum();
        (gw + gr) / self.sensing_threshold(d, c)
    }

    /// `||h_r||²` of the echo from direction cosine `c` (MRC toward it).
    fn echo_gain(&self, c: f64) -> f64 {
        let sys = self.field.sys;
        let (alpha, beta) = self.mix_weights(0);
        match self.field.echo_scatter(self.s) {
            None => sys.rx_antennas as f64,
            Some(gr) => {
                let n = sys.rx_antennas as f64;
                let ar_gr = steer_dot(self.two_pi_delta() * c, gr.as_slice());
                alpha * alpha * n + beta * beta * gr.norm_squared() + 2.0 * alpha * beta * ar_gr.re
            }
        }
    }

    /// The worst Eve point of a transmission with a stream, and its SINR.
    pub fn tx_worst_eve(&self, probe: &TxProbe<'_>) -> (DiscPoint, f64) {
        self.eve_peaks_by(|e, p| self.eve_sinr(probe, e, p)).into_iter().max_by(|a, b| a.1.total_cmp(&b.1)).expect("every listener has a point")
    }

    /// The worst sensing point of a transmission with a stream, and its margin.
    pub fn tx_worst_sensing(&self, probe: &TxProbe<'_>) -> (Point2, f64) {
        self.sensing_dips_by(|p| self.tx_sensing_margin(probe, p)).into_iter().min_by(|a, b| a.1.total_cmp(&b.1)).expect("the UT has a point")
    }

    /// The worst point of the UT's disc for the angle's CRB limit (MODEL.md §11), and its margin
    /// `(F − |G|²/E)/κ` there (≥ 1: the limit holds). `F − |G|²/E` depends on `p` only through
    /// the direction cosine and `κ` grows with the distance at a fixed one, so the worst point is
    /// on the boundary, as for the echo. With one stream the margin is the echo margin of
    /// [`SlotListeners::tx_sensing_margin`] (fact 16); a stream can raise it alone (fact 17).
    pub fn tx_worst_angle(&self, tx: &crate::solver::slot::Transmission) -> (Point2, f64) {
        self.sensing_dips_by(|p| crate::solver::crb::AngleLink::at(self.field, self.q, p).margin(tx))
        .into_iter()
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .expect("the UT has a point")
    }

    /// The largest change of `ψ` along the boundary of a disc of radius `r` around `centre`:
    /// `|∇c| ≤ 1/d ≤ 1/H`, so at most `2πδ·2πr/H`, and never more than `2·2πδ·2` (`c` sweeps
    /// `[−1, 1]` twice around any closed curve).
    fn circle_psi_span(&self, r: f64) -> f64 {
        let h = self.field.sys.altitude_m;
        (self.two_pi_delta() * 2.0 * std::f64::consts::PI * r / h).min(self.two_pi_delta() * 4.0)
    }

    /// The chord `p.y = q.y` of listener `e`'s disc, `(x_lo, x_hi)`, if the line meets the disc.
    fn chord(&self, e: usize) -> Option<(f64, f64)> {
        let (c, r) = (self.estimate(e), self.radius(e));
        let dy = self.q[1] - c[1];
        (dy.abs() < r).then(|| {
            let half = (r * r - dy * dy).sqrt();
            (c[0] - half, c[0] + half)
        })
    }

    /// The worst Eve point over every listener and disc, with its SNR.
    pub fn worst_eve(&self, probe: &Probe<'_>) -> (DiscPoint, f64) {
        self.eve_peaks(probe).into_iter().max_by(|a, b| a.1.total_cmp(&b.1)).expect("every listener has a point")
    }

    /// The refined local maxima of the Eve SNR over every listener's disc (boundary and chord;
    /// the estimate for a point), each with its SNR; the worst Eve point is the largest.
    pub fn eve_peaks(&self, probe: &Probe<'_>) -> Vec<(DiscPoint, f64)> {
        self.eve_peaks_by(|e, p| self.eve_snr(probe, e, p))
    }

    /// The refined local maxima of any Eve figure `snr(e, p)` that, for a fixed direction
    /// cosine, grows as the distance shrinks (an SNR, or an SINR against a stream): on each
    /// disc's boundary and chord (module docs).
    pub fn eve_peaks_by(&self, snr: impl Fn(usize, Point2) -> f64) -> Vec<(DiscPoint, f64)> {
        let nt = self.field.sys.tx_antennas;
        let mut out = Vec::new();
        for e in 0..self.listener_count() {
            let centre = self.estimate(e);
            let r = self.radius(e);
            let f = |p: Point2| snr(e, p);
            if r <= 0.0 {
                out.push((DiscPoint { listener: e, p: centre }, f(centre)));
                continue;
            }
            let circle = |t: f64| [centre[0] + r * t.cos(), centre[1] + r * t.sin()];
            let n = samples_for(self.circle_psi_span(r), nt, MIN_CIRCLE_SAMPLES);
            for (t, v) in extrema(|t| f(circle(t)), 0.0, 2.0 * std::f64::consts::PI, n, true, Sense::Max) {
                out.push((DiscPoint { listener: e, p: circle(t) }, v));
            }
            if let Some((lo, hi)) = self.chord(e) {
                let line = |x: f64| [x, self.q[1]];
                let span = self.two_pi_delta() * (hi - lo) / self.field.sys.altitude_m;
                let n = samples_for(span, nt, MIN_CHORD_SAMPLES);
                for (x, v) in extrema(|x| f(line(x)), lo, hi, n, false, Sense::Max) {
                    out.push((DiscPoint { listener: e, p: line(x) }, v));
                }
            }
        }
        out
    }

    /// The worst sensing point of the UT's disc (on its boundary), with its margin.
    pub fn worst_sensing(&self, probe: &Probe<'_>) -> (Point2, f64) {
        self.sensing_dips(probe).into_iter().min_by(|a, b| a.1.total_cmp(&b.1)).expect("the UT has a point")
    }

    /// The refined local minima of the sensing margin on the UT disc's boundary (the estimate
    /// for a point target), each with its margin; the worst sensing point is the smallest.
    pub fn sensing_dips(&self, probe: &Probe<'_>) -> Vec<(Point2, f64)> {
        self.sensing_dips_by(|p| self.sensing_margin(probe, p))
    }

    /// The refined local minima of any sensing margin `margin(p)` that, for a fixed direction
    /// cosine, falls with the distance (every echo does): on the UT disc's boundary.
    pub fn sensing_dips_by(&self, margin: impl Fn(Point2) -> f64) -> Vec<(Point2, f64)> {
        let centre = self.estimate(0);
        let r = self.radius(0);
        if r <= 0.0 {
            return vec![(centre, margin(centre))];
        }
        let circle = |t: f64| [centre[0] + r * t.cos(), centre[1] + r * t.sin()];
        let n = samples_for(self.circle_psi_span(r), self.field.sys.tx_antennas, MIN_CIRCLE_SAMPLES);
        extrema(|t| margin(circle(t)), 0.0, 2.0 * std::f64::consts::PI, n, true, Sense::Min)
            .into_iter()
            .map(|(t, v)| (circle(t), v))
            .collect()
    }

    /// The boundary points of the UT's disc where the direction cosine is extreme, nearest and
    /// farthest: where a beam that covers the estimate runs out first. Empty for `r = 0`.
    pub fn sensing_seeds(&self) -> Vec<Point2> {
        let centre = self.estimate(0);
        let r = self.radius(0);
        if r <= 0.0 {
            return vec![centre];
        }
        let dir = [centre[0] - self.q[0], centre[1] - self.q[1]];
        let len = dir[0].hypot(dir[1]);
        let u = if len > 1e-9 { [dir[0] / len, dir[1] / len] } else { [1.0, 0.0] };
        vec![
            [centre[0] - r * u[0], centre[1] - r * u[1]],
            [centre[0] + r * u[0], centre[1] + r * u[1]],
            [centre[0] - r * u[1], centre[1] + r * u[0]],
            [centre[0] + r * u[1], centre[1] - r * u[0]],
            [centre[0] - r, centre[1]],
            [centre[0] + r, centre[1]],
        ]
    }
}

#[derive(Clone, Copy, PartialEq)]
enum Sense {
    Max,
    Min,
}

/// The local extrema of `f` on `[lo, hi]` (periodic when `periodic`) that could be its global
/// one: `n` samples, then golden-section refinement around every sampled local extremum within
/// [`REFINE_RATIO`] of the sampled best. The global extremum is the best of them.
fn extrema(f: impl Fn(f64) -> f64, lo: f64, hi: f64, n: usize, periodic: bool, sense: Sense) -> Vec<(f64, f64)> {
    let n = n.max(3);
    let step = if periodic { (hi - lo) / n as f64 } else { (hi - lo) / (n - 1) as f64 };
    let ts: Vec<f64> = (0..n).map(|i| lo + step * i as f64).collect();
    let vs: Vec<f64> = ts.iter().map(|&t| f(t)).collect();
    let better = |a: f64, b: f64| match sense {
        Sense::Max => a > b,
        Sense::Min => a < b,
    };
    let mut sampled_best = vs[0];
    for &v in &vs {
        if better(v, sampled_best) {
            sampled_best = v;
        }
    }
    let worth = |v: f64| match sense {
        Sense::Max => v >= REFINE_RATIO * sampled_best,
        Sense::Min => v * REFINE_RATIO <= sampled_best,
    };
    let mut out = Vec::new();
    for i in 0..n {
        let (prev, next) = if periodic {
            ((i + n - 1) % n, (i + 1) % n)
        } else {
            (i.saturating_sub(1), (i + 1).min(n - 1))
        };
        let v = vs[i];
        let local = !better(vs[prev], v) && !better(vs[next], v);
        if !local {
            continue;
        }
        let (a, b) = if periodic || (i > 0 && i + 1 < n) {
            (ts[i] - step, ts[i] + step)
        } else if i == 0 {
            (ts[0], ts[0] + step)
        } else {
            (ts[n - 1] - step, ts[n - 1])
        };
        if !worth(v) {
            let screened = sense == Sense::Min && (1..NULL_SCREEN * 2).any(|k| worth(f(a + (b - a) * k as f64 / (NULL_SCREEN * 2) as f64)));
            if !screened {
                continue;
            }
        }
        let (t, fv) = golden(&f, a, b, sense);
        // A refinement never reports worse than the sample it started from.
        out.push(if better(v, fv) { (ts[i], v) } else { (t, fv) });
    }
    if out.is_empty() {
        // A constant stretch: every sample ties.
        out.push((ts[0], vs[0]));
    }
    out
}

/// The extremum of `f` (see [`extrema`]).
#[cfg(test)]
fn extremum(f: impl Fn(f64) -> f64, lo: f64, hi: f64, n: usize, periodic: bool, sense: Sense) -> (f64, f64) {
    let key = |v: f64| if sense == Sense::Max { v } else { -v };
    extrema(f, lo, hi, n, periodic, sense).into_iter().max_by(|a, b| key(a.1).total_cmp(&key(b.1))).expect("never empty")
}

/// Golden-section search for the extremum of a unimodal stretch of `f` on `[a, b]`; the ends
/// are candidates too (so a monotone stretch returns its better end).
fn golden(f: &impl Fn(f64) -> f64, mut a: f64, mut b: f64, sense: Sense) -> (f64, f64) {
    let inv_phi = (5f64.sqrt() - 1.0) / 2.0;
    let key = |v: f64| if sense == Sense::Max { v } else { -v };
    let (ea, eb) = (a, b);
    let mut c = b - inv_phi * (b - a);
    let mut d = a + inv_phi * (b - a);
    let (mut fc, mut fd) = (f(c), f(d));
    for _ in 0..GOLDEN_STEPS {
        if key(fc) >= key(fd) {
            b = d;
            d = c;
            fd = fc;
            c = b - inv_phi * (b - a);
            fc = f(c);
        } else {
            a = c;
            c = d;
            fc = fd;
            d = a + inv_phi * (b - a);
            fd = f(d);
        }
    }
    let mut best = if key(fc) >= key(fd) { (c, fc) } else { (d, fd) };
    for t in [ea, eb] {
        let v = f(t);
        if key(v) > key(best.1) {
            best = (t, v);
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn golden_section_finds_an_interior_maximum_and_a_monotone_end() {
        let (t, v) = golden(&|x: f64| -(x - 0.3) * (x - 0.3), 0.0, 1.0, Sense::Max);
        assert!((t - 0.3).abs() < 1e-9 && v.abs() < 1e-15, "{t} {v}");
        let (t, _) = golden(&|x: f64| x, 0.0, 1.0, Sense::Max);
        assert_eq!(t, 1.0);
        let (t, _) = golden(&|x: f64| (x - 0.7).abs(), 0.0, 1.0, Sense::Min);
        assert!((t - 0.7).abs() < 1e-9);
    }

    /// A peak between samples is found: `cos(40t)²` (fastest harmonic 80) at eight samples per period.
    #[test]
    fn sampled_extremum_refines_to_the_true_peak() {
        let f = |t: f64| (1.0 + 0.1 * t.sin()) * (40.0 * (t - 0.0123)).cos().powi(2);
        let (_, v) = extremum(f, 0.0, 2.0 * std::f64::consts::PI, 640, true, Sense::Max);
        let dense = (0..2_000_000).map(|i| f(i as f64 * 2.0 * std::f64::consts::PI / 2e6)).fold(f64::MIN, f64::max);
        assert!(v >= dense - 1e-12, "{v} < {dense}");
    }
}
