//! Channels of MODEL.md §1: ULA steering vectors, Rician small-scale fading with seeded
//! per-slot, per-link draws, path loss, and the per-slot scalars the solvers use.

use nalgebra::{Complex, DVector};
use rand::SeedableRng;
use rand_chacha::ChaCha20Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::model::{ChannelModel, Point2, System};

pub type C64 = Complex<f64>;
pub type CVec = DVector<C64>;

/// `a_N(c)_n = exp(j·2π·δ·n·c)`, `n = 0..N−1`; `||a||² = N`.
pub fn steering(n: usize, spacing_wavelengths: f64, cosine: f64) -> CVec {
    let phase = 2.0 * std::f64::consts::PI * spacing_wavelengths * cosine;
    CVec::from_iterator(n, (0..n).map(|k| C64::from_polar(1.0, phase * k as f64)))
}

/// `Q = ||ḃ||² − |bᴴḃ|²/N` of the `N`-element steering vector `b = a_N(u)` and its derivative
/// `ḃ_n = j2πδn·b_n` (MODEL.md fact 16): how sharply the array resolves the direction cosine.
/// With `Σn = N(N−1)/2` and `Σn² = N(N−1)(2N−1)/6` it is `(2πδ)²·N(N²−1)/12`; 0 for `N = 1`.
pub fn angle_curvature(n: usize, spacing_wavelengths: f64) -> f64 {
    let n = n as f64;
    (2.0 * std::f64::consts::PI * spacing_wavelengths).powi(2) * n * (n * n - 1.0) / 12.0
}

/// The Rician scatter components `g ~ CN(0, I)` of every slot and link, drawn once from the
/// seed. Each link has its own ChaCha20 stream (device 0, target-tx 1, target-rx 2; device
/// `k ≥ 1` of several uses `2 + k`, [`System::device_stream`]) read slot by slot, each entry
/// as `(re, im)` standard normals scaled by `1/√2`; so the draws do not
/// depend on the trajectory and are identical on every machine.
#[derive(Debug, Clone)]
pub struct Scatter {
    pub device: Vec<CVec>,
    pub target_tx: Vec<CVec>,
    pub target_rx: Vec<CVec>,
    /// Passive eavesdroppers' transmit-side scatter (MODEL.md §9), `[j][slot]`, from their own
    /// streams (`2 + K + j`); empty without eavesdroppers.
    pub eavesdroppers: Vec<Vec<CVec>>,
}

impl Scatter {
    pub fn draw(sys: &System) -> Option<Scatter> {
        if sys.model == ChannelModel::Los {
            return None;
        }
        let stream = |id: u64, n: usize| -> Vec<CVec> {
            let mut rng = ChaCha20Rng::seed_from_u64(sys.seed);
            rng.set_stream(id);
            let scale = std::f64::consts::FRAC_1_SQRT_2;
            (0..sys.slots)
                .map(|_| {
                    CVec::from_iterator(
                        n,
                        (0..n).map(|_| {
                            let re: f64 = StandardNormal.sample(&mut rng);
                            let im: f64 = StandardNormal.sample(&mut rng);
                            C64::new(re * scale, im * scale)
                        }),
                    )
                })
                .collect()
        };
        Some(Scatter {
            device: stream(sys.device_stream, sys.tx_antennas),
            target_tx: stream(1, sys.tx_antennas),
            target_rx: stream(2, sys.rx_antennas),
            eavesdroppers: sys.listeners.iter().skip(1).map(|e| stream(e.stream, sys.tx_antennas)).collect(),
        })
    }
}

/// The channel field of a scenario: gives every slot's vectors at any UAV position.
#[derive(Debug, Clone)]
pub struct ChannelField<'a> {
    pub sys: &'a System,
    scatter: Option<Scatter>,
    /// Per slot `(||g_d||², ||g_e||², ||g_r||², g_eᴴg_d)`, for [`ChannelField::gains`].
    scatter_products: Vec<(f64, f64, f64, C64)>,
    /// Beams derived from this field at a slot and a cell of UAV positions (the robust
    /// feasibility beams of `solver::robust::arc`), shared by the solve's threads.
    pub cell_beams: CellBeams,
}

/// A memo from `(slot, cell x, cell y)` to a beam computed at the cell's centre (or `None`).
/// Each entry is a function of its key alone, so the memo never changes a result, whichever
/// thread fills it first.
#[derive(Debug, Clone, Default)]
pub struct CellBeams(std::sync::Arc<std::sync::Mutex<std::collections::HashMap<(usize, i64, i64), Option<CVec>>>>);

impl CellBeams {
    /// The entry of `key`, computed by `compute` (outside the lock) if absent.
    pub fn get_or_compute(&self, key: (usize, i64, i64), compute: impl FnOnce() -> Option<CVec>) -> Option<CVec> {
        if let Some(v) = self.0.lock().unwrap_or_else(|e| e.into_inner()).get(&key) {
            return v.clone();
        }
        let v = compute();
        self.0.lock().unwrap_or_else(|e| e.into_inner()).entry(key).or_insert(v).clone()
    }
}

/// The inner products of one slot's channels at one position, without forming the vectors.
#[derive(Debug, Clone, Copy)]
pub struct SlotGains {
    pub hd2: f64,
    pub he2: f64,
    pub hr2: f64,
    /// `h_eᴴh_d`.
    pub cross: C64,
    pub dist_device_m: f64,
    pub dist_target_m: f64,
    /// The target's direction cosine `c_e`.
    pub cos_target: f64,
    /// The sensing vector's products when it is not `h_e` ([`ChannelField::sensing_apart`]);
    /// `None` where sensing bounds `|h_eᴴw|²` itself.
    pub sensing: Option<SensingGains>,
}

/// The products of the sensing vector `h_s = a_Nt(c_e)` (the target's LoS steering vector, which
/// an angle-CRB limit bounds under Rician channels, MODEL.md §11) with the slot's channels.
#[derive(Debug, Clone, Copy)]
pub struct SensingGains {
    /// `||h_s||² = Nt`.
    pub hs2: f64,
    /// `h_sᴴh_e`.
    pub hs_he: C64,
    /// `h_sᴴh_d`.
    pub hs_hd: C64,
    /// The `||h_r||²` of the threshold: `Nr`, the LoS part's (fact 16).
    pub echo_gain: f64,
}

/// How one slot's channels move with the UAV's horizontal position ([`ChannelField::slopes`]).
#[derive(Debug, Clone, Copy)]
pub struct ChannelSlopes {
    /// `products[k][X][Y] = (∂h_X/∂q_k)ᴴh_Y`, `k` over `(x, y)`, `X` and `Y` over
    /// `(h_d, h_e, h_s)`: the moving channel on the left, the held one on the right (1/m).
    pub products: [[[C64; 3]; 3]; 2],
    /// `∂ ln a/∂q`, `∂ ln b/∂q`, `∂ ln c/∂q` (1/m).
    pub log_a: [f64; 2],
    pub log_b: [f64; 2],
    pub log_c: [f64; 2],
}

/// Phasor recurrences are re-anchored every this many antennas against drift.
const REANCHOR: usize = 32;

/// The five steering–scatter products of one slot in one pass over the antennas:
/// `(a_dᴴg_d, a_dᴴg_e, a_eᴴg_d, a_eᴴg_e, a_{r,e}ᴴg_r)` with `a(θ)_n = e^{jθn}`.
/// One fused loop instead of five reads each scatter entry once and shares the two phasor
/// recurrences; every accumulator sums the same terms in the same order as five separate
/// passes would, so the result is bit-for-bit that of [`steer_dot`].
fn steer_dots(theta_d: f64, theta_e: f64, g_d: &CVec, g_e: &CVec, g_r: &CVec) -> [C64; 5] {
    let (step_d, step_e) = (C64::from_polar(1.0, -theta_d), C64::from_polar(1.0, -theta_e));
    let (mut ph_d, mut ph_e) = (C64::from(1.0), C64::from(1.0));
    let zero = C64::from(0.0);
    let mut acc = [zero; 5];
    let nt = g_d.len().min(g_e.len());
    let nr = g_r.len();
    let (gd, ge, gr) = (g_d.as_slice(), g_e.as_slice(), g_r.as_slice());
    for n in 0..nt.max(nr) {
        if n % REANCHOR == 0 && n > 0 {
            ph_d = C64::from_polar(1.0, -theta_d * n as f64);
            ph_e = C64::from_polar(1.0, -theta_e * n as f64);
        }
        if n < nt {
            acc[0] += ph_d * gd[n];
            acc[1] += ph_d * ge[n];
            acc[2] += ph_e * gd[n];
            acc[3] += ph_e * ge[n];
        }
        if n < nr {
            acc[4] += ph_e * gr[n];
        }
        ph_d *= step_d;
        ph_e *= step_e;
    }
    acc
}

/// `Σₙ e^{−jθn}·g_n = a(θ)ᴴg` by a phasor recurrence (no allocation).
#[cfg(test)]
fn steer_dot(theta: f64, g: &CVec) -> C64 {
    let step = C64::from_polar(1.0, -theta);
    let mut ph = C64::from(1.0);
    let mut acc = C64::from(0.0);
    for (n, gn) in g.iter().enumerate() {
        if n % REANCHOR == 0 {
            ph = C64::from_polar(1.0, -theta * n as f64); // re-anchor against drift
        }
        acc += ph * gn;
        ph *= step;
    }
    acc
}

/// `a_N(θ₁)ᴴa_N(θ₂) = Σₙ e^{j(θ₂−θ₁)n}` in closed form.
fn steer_steer(n: usize, theta1: f64, theta2: f64) -> C64 {
    let x = theta2 - theta1;
    let half = 0.5 * x;
    let sin_half = half.sin();
    if sin_half.abs() < 1e-12 {
        return C64::from(n as f64); // x ≡ 0 (mod 2π): every term is 1
    }
    // Σ e^{jxn} = e^{jx(N−1)/2} · sin(Nx/2)/sin(x/2)
    C64::from_polar((n as f64 * half).sin() / sin_half, half * (n as f64 - 1.0))
}

/// One slot's channels at one UAV position, with the scalars of MODEL.md §2–3.
#[derive(Debug, Clone)]
pub struct SlotChannel {
    pub h_d: CVec,
    pub h_e: CVec,
    pub h_r: CVec,
    /// The target's LoS steering vector `a_Nt(c_e)` where sensing bounds it rather than `h_e`
    /// ([`ChannelField::sensing_apart`]); `None` elsewhere. Read through [`SlotChannel::h_s`].
    sensing_los: Option<CVec>,
    /// The `||h_r||²` the threshold `c` uses: `||h_r||²`, or `Nr` where sensing is apart.
    pub echo_gain: f64,
    /// 3-D distances in m.
    pub dist_device_m: f64,
    pub dist_target_m: f64,
    /// `a = ρ d_d^−κ / σ_d²` (1/W).
    pub a: f64,
    /// `b = ρ d_e^−κ / σ_e²` (1/W).
    pub b: f64,
    /// `|β|² = ς ρ² d_e^(−2α)`.
    pub beta2: f64,
    /// Sensing threshold on `|h_sᴴw|²` with MRC: `c = γ_min σ_r² / (|β|² ||h_r||²)` (W).
    pub c: f64,
}

impl SlotChannel {
    /// The sensing vector, whose beam gain sensing bounds (`|h_sᴴw|² ≥ c`): `h_e`, but under an
    /// angle-CRB limit with Rician channels the target's LoS steering vector `a_Nt(c_e)`.
    pub fn h_s(&self) -> &CVec {
        self.sensing_los.as_ref().unwrap_or(&self.h_e)
    }

    /// `||h_r||²·||h_s||²`: the gain product of fact 5's sensing disc.
    pub fn sensing_gain_product(&self) -> f64 {
        self.echo_gain * self.h_s().norm_squared()
    }
}

/// Distance and direction cosine (w.r.t. the x axis) from the UAV at `q` to a ground node.
pub fn geometry(q: Point2, node: Point2, altitude_m: f64) -> (f64, f64) {
    let dx = node[0] - q[0];
    let dy = node[1] - q[1];
    let d = (dx * dx + dy * dy + altitude_m * altitude_m).sqrt();
    (d, dx / d)
}

impl<'a> ChannelField<'a> {
    pub fn new(sys: &'a System) -> Self {
        let scatter = Scatter::draw(sys);
        let scatter_products = match &scatter {
            None => Vec::new(),
            Some(sc) => (0..sys.slots)
                .map(|s| {
                    (
                        sc.device[s].norm_squared(),
                        sc.target_tx[s].norm_squared(),
                        sc.target_rx[s].norm_squared(),
                        sc.target_tx[s].dotc(&sc.device[s]),
                    )
                })
                .collect(),
        };
        ChannelField { sys, scatter, scatter_products, cell_beams: CellBeams::default() }
    }

    /// `||h_d||², ||h_e||², ||h_r||², h_eᴴh_d` of slot `s` at `q` in O(N) without allocating:
    /// with `h = α·a + β·g`, every product expands into steering–steering sums (closed form),
    /// steering–scatter sums (one pass each) and scatter–scatter sums (precomputed per slot).
    pub fn gains(&self, s: usize, q: Point2) -> SlotGains {
        let sys = self.sys;
        let (dd, cd) = geometry(q, sys.device_m[s], sys.altitude_m);
        let (de, ce) = geometry(q, sys.target_m[s], sys.altitude_m);
        let two_pi_delta = 2.0 * std::f64::consts::PI * sys.spacing_wavelengths;
        let (td, te) = (two_pi_delta * cd, two_pi_delta * ce);
        let nt = sys.tx_antennas as f64;
        let nr = sys.rx_antennas as f64;
        let Some(sc) = &self.scatter else {
            return SlotGains { hd2: nt, he2: nt, hr2: nr, cross: steer_steer(sys.tx_antennas, te, td), dist_device_m: dd, dist_target_m: de, cos_target: ce, sensing: None };
        };
        let (gd2, ge2, gr2, ge_gd) = self.scatter_products[s];
        let (kd, ke) = (sys.rician_k_device, sys.rician_k_target);
        let (ad, bd) = ((kd / (1.0 + kd)).sqrt(), (1.0 / (1.0 + kd)).sqrt());
        let (ae, be) = ((ke / (1.0 + ke)).sqrt(), (1.0 / (1.0 + ke)).sqrt());
        let [ad_gd, ad_ge, ae_gd, ae_ge, ar_gr] = steer_dots(td, te, &sc.device[s], &sc.target_tx[s], &sc.target_rx[s]);
        let hd2 = ad * ad * nt + bd * bd * gd2 + 2.0 * ad * bd * ad_gd.re;
        let he2 = ae * ae * nt + be * be * ge2 + 2.0 * ae * be * ae_ge.re;
        let hr2 = ae * ae * nr + be * be * gr2 + 2.0 * ae * be * ar_gr.re;
        // h_eᴴh_d = αeαd a_eᴴa_d + αeβd a_eᴴg_d + βeαd g_eᴴa_d + βeβd g_eᴴg_d
        let ae_ad = steer_steer(sys.tx_antennas, te, td);
        let cross = ae_ad * (ae * ad) + ae_gd * (ae * bd) + ad_ge.conj() * (be * ad) + ge_gd * (be * bd);
        // h_s = a_e: a_eᴴh_e = αe·Nt + βe·a_eᴴg_e, a_eᴴh_d = αd·a_eᴴa_d + βd·a_eᴴg_d.
        let sensing = self.sensing_apart().then(|| SensingGains {
            hs2: nt,
            hs_he: C64::from(ae * nt) + ae_ge * be,
            hs_hd: ae_ad * ad + ae_gd * bd,
            echo_gain: nr,
        });
        SlotGains { hd2, he2, hr2, cross, dist_device_m: dd, dist_target_m: de, cos_target: ce, sensing }
    }

    /// How slot `s`'s channels at `q` move with the UAV, for gradients by the envelope theorem
    /// (a beam held fixed while the channels move): with `h_X(q) = α_X·a(θ_X(q)) + β_X·g_X`,
    /// `θ_X = 2πδ·c_X(q)` and `∂a(θ)/∂θ = j·n·a(θ)`,
    ///
    /// ```text
    ///   (∂h_X/∂q_k)ᴴh_Y = −j·α_X·(∂θ_X/∂q_k)·Σₙ n·e^{−jθ_X n}·h_{Y,n},
    ///   ∂c_X/∂q_x = −(1 − c_X²)/d_X,   ∂c_X/∂q_y = c_X·(p_y − q_y)/d_X²,
    /// ```
    ///
    /// over `X, Y ∈ (h_d, h_e, h_s)` (`h_s = a_Nt(c_e)` where sensing is apart, else `h_e`), and
    /// the logarithmic slopes of the per-gain SNRs `a ∝ d_d^−κ`, `b ∝ d_e^−κ` and of the sensing
    /// threshold `c ∝ d_e^{2α}` (times `1/(1 − c_e²)` under a CRB limit). The sums come from one
    /// pass over the antennas, as in [`ChannelField::gains`]. `None` where the threshold's echo
    /// gain moves with the UAV (Rician channels with sensing through `h_e`), which this leaves out.
    pub fn slopes(&self, s: usize, q: Point2) -> Option<ChannelSlopes> {
        if self.scatter.is_some() && !self.sensing_apart() {
            return None;
        }
        let sys = self.sys;
        let (pd, pe) = (sys.device_m[s], sys.target_m[s]);
        let (dd, cd) = geometry(q, pd, sys.altitude_m);
        let (de, ce) = geometry(q, pe, sys.altitude_m);
        let two_pi_delta = 2.0 * std::f64::consts::PI * sys.spacing_wavelengths;
        let (td, te) = (two_pi_delta * cd, two_pi_delta * ce);
        let cosine_slope = |d: f64, c: f64, p: Point2| [-(1.0 - c * c) / d, c * (p[1] - q[1]) / (d * d)];
        let (dtd, dte) = (cosine_slope(dd, cd, pd).map(|v| two_pi_delta * v), cosine_slope(de, ce, pe).map(|v| two_pi_delta * v));
        let n = sys.tx_antennas;
        // Σₙ n = N(N−1)/2 (θ_X = θ_Y), and W = Σₙ n·e^{j(θ_e − θ_d)n}.
        let w0 = C64::from((n * n.saturating_sub(1)) as f64 / 2.0);
        let zero = C64::from(0.0);
        let (step_d, step_e) = (C64::from_polar(1.0, -td), C64::from_polar(1.0, -te));
        let (mut ph_d, mut ph_e) = (C64::from(1.0), C64::from(1.0));
        // [Σ n·ph_d·g_d, Σ n·ph_d·g_e, Σ n·ph_e·g_d, Σ n·ph_e·g_e], ph_X = e^{−jθ_X n}.
        let mut weighted = [zero; 4];
        let mut w = zero;
        let scatter = self.scatter.as_ref().map(|sc| (sc.device[s].as_slice(), sc.target_tx[s].as_slice()));
        for k in 0..n {
            if k % REANCHOR == 0 && k > 0 {
                ph_d = C64::from_polar(1.0, -td * k as f64);
                ph_e = C64::from_polar(1.0, -te * k as f64);
            }
            let kf = k as f64;
            w += ph_d * ph_e.conj() * kf;
            if let Some((gd, ge)) = scatter {
                weighted[0] += ph_d * gd[k] * kf;
                weighted[1] += ph_d * ge[k] * kf;
                weighted[2] += ph_e * gd[k] * kf;
                weighted[3] += ph_e * ge[k] * kf;
            }
            ph_d *= step_d;
            ph_e *= step_e;
        }
        let mix = |k: f64| if self.scatter.is_some() { ((k / (1.0 + k)).sqrt(), (1.0 / (1.0 + k)).sqrt()) } else { (1.0, 0.0) };
        let ((ad, bd), (ae, be)) = (mix(sys.rician_k_device), mix(sys.rician_k_target));
        // T_X(h_Y) = Σₙ n·e^{−jθ_X n}·h_{Y,n}, rows X ∈ (d, e), columns Y ∈ (d, e, s).
        let sensing = |t_x_ae: C64, t_x_ge: C64| if self.sensing_apart() { t_x_ae } else { t_x_ae * ae + t_x_ge * be };
        let t_d = [w0 * ad + weighted[0] * bd, w * ae + weighted[1] * be, sensing(w, weighted[1])];
        let t_e = [w.conj() * ad + weighted[2] * bd, w0 * ae + weighted[3] * be, sensing(w0, weighted[3])];
        let (alpha_s, t_s) = if self.sensing_apart() { (1.0, t_e) } else { (ae, t_e) };
        let j = C64::new(0.0, 1.0);
        let products = [0, 1].map(|k| {
            let row = |alpha: f64, slope: f64, t: &[C64; 3]| t.map(|v| -j * v * (alpha * slope));
            [row(ad, dtd[k], &t_d), row(ae, dte[k], &t_e), row(alpha_s, dte[k], &t_s)]
        });
        let distance_log_slope = |d: f64, p: Point2| [(q[0] - p[0]) / (d * d), (q[1] - p[1]) / (d * d)];
        let (ld, le) = (distance_log_slope(dd, pd), distance_log_slope(de, pe));
        let cosine_e = cosine_slope(de, ce, pe);
        let crb = if sys.angle_crb_limited { 2.0 * ce / (1.0 - ce * ce) } else { 0.0 };
        Some(ChannelSlopes {
            products,
            log_a: ld.map(|v| -sys.kappa * v),
            log_b: le.map(|v| -sys.kappa * v),
            log_c: [0, 1].map(|k| 2.0 * sys.alpha * le[k] + crb * cosine_e[k]),
        })
    }

    fn mix(&self, los: CVec, k: f64, g: Option<&CVec>) -> CVec {
        match g {
            None => los,
            Some(g) => los * C64::from((k / (1.0 + k)).sqrt()) + g * C64::from((1.0 / (1.0 + k)).sqrt()),
        }
    }

    /// Channels of slot `s` (0-based) with the UAV at horizontal position `q`.
    pub fn at(&self, s: usize, q: Point2) -> SlotChannel {
        let sys = self.sys;
        let (dd, cd) = geometry(q, sys.device_m[s], sys.altitude_m);
        let (de, ce) = geometry(q, sys.target_m[s], sys.altitude_m);
        let sc = self.scatter.as_ref();
        let h_d = self.mix(
            steering(sys.tx_antennas, sys.spacing_wavelengths, cd),
            sys.rician_k_device,
            sc.map(|x| &x.device[s]),
        );
        let h_e = self.mix(
            steering(sys.tx_antennas, sys.spacing_wavelengths, ce),
            sys.rician_k_target,
            sc.map(|x| &x.target_tx[s]),
        );
        let h_r = self.mix(
            steering(sys.rx_antennas, sys.spacing_wavelengths, ce),
            sys.rician_k_target,
            sc.map(|x| &x.target_rx[s]),
        );
        let (sensing_los, echo_gain) = if self.sensing_apart() {
            (Some(steering(sys.tx_antennas, sys.spacing_wavelengths, ce)), sys.rx_antennas as f64)
        } else {
            (None, h_r.norm_squared())
        };
        let scalars = self.scalars(dd, de, ce, echo_gain);
        SlotChannel { h_d, h_e, h_r, sensing_los, echo_gain, dist_device_m: dd, dist_target_m: de, ..scalars }
    }

    /// Sensing bounds another vector than the leak's: an angle-CRB limit with Rician channels,
    /// where the CRB uses the LoS parts (MODEL.md §11) while the echo and the leak use `h_e`,
    /// so the beam step has three vectors ([`crate::solver::split_beam`]).
    pub fn sensing_apart(&self) -> bool {
        self.sys.angle_crb_limited && self.scatter.is_some()
    }

    fn scalars(&self, dd: f64, de: f64, ce: f64, hr2: f64) -> SlotChannel {
        let sys = self.sys;
        let a = sys.ref_gain * dd.powf(-sys.kappa) / sys.noise_device_w;
        let b = sys.ref_gain * de.powf(-sys.kappa) / sys.noise_eve_w;
        let beta2 = sys.echo_path_gain(de);
        let c = self.sensing_threshold(de, ce, hr2);
        SlotChannel {
            h_d: CVec::zeros(0),
            h_e: CVec::zeros(0),
            h_r: CVec::zeros(0),
            sensing_los: None,
            echo_gain: hr2,
            dist_device_m: dd,
            dist_target_m: de,
            a,
            b,
            beta2,
            c,
        }
    }

    /// MODEL.md §9: the channels of a listener (the UT is listener 0, passive eavesdropper `j` is
    /// `j + 1`) toward any ground point `p`, with the UAV at `q`. §1's formula with the distance
    /// and direction cosine of `p`; the slot's scatter belongs to the node and does not move.
    /// Returns `(h, d)`: the transmit-side channel and the 3-D distance, m.
    pub fn listener_channel(&self, e: usize, s: usize, q: Point2, p: Point2) -> (CVec, f64) {
        let sys = self.sys;
        let (d, c) = geometry(q, p, sys.altitude_m);
        let h = self.mix(steering(sys.tx_antennas, sys.spacing_wavelengths, c), sys.listeners[e].rician_k, self.listener_scatter(e, s));
        (h, d)
    }

    /// The UT's receive-side channel `h_r` toward ground point `p` (UAV at `q`).
    pub fn echo_channel(&self, s: usize, q: Point2, p: Point2) -> CVec {
        let sys = self.sys;
        let (_, c) = geometry(q, p, sys.altitude_m);
        self.mix(steering(sys.rx_antennas, sys.spacing_wavelengths, c), sys.listeners[0].rician_k, self.echo_scatter(s))
    }

    /// Listener `e`'s transmit-side scatter in slot `s`; `None` with the LoS model.
    pub fn listener_scatter(&self, e: usize, s: usize) -> Option<&CVec> {
        let sc = self.scatter.as_ref()?;
        Some(if e == 0 { &sc.target_tx[s] } else { &sc.eavesdroppers[e - 1][s] })
    }

    /// The UT's receive-side scatter in slot `s`; `None` with the LoS model.
    pub fn echo_scatter(&self, s: usize) -> Option<&CVec> {
        self.scatter.as_ref().map(|sc| &sc.target_rx[s])
    }

    /// Eve SNR per unit `|hᴴw|²` of listener `e` at distance `d_m`: `ρ d^−κ / σ_e²` (1/W).
    pub fn listener_snr_per_gain(&self, e: usize, d_m: f64) -> f64 {
        let sys = self.sys;
        sys.ref_gain * d_m.powf(-sys.kappa) / sys.listeners[e].noise_w
    }

    /// The sensing threshold on `|h_e(p)ᴴw|²` for an echo from distance `d_m` and direction
    /// cosine `cos` combined by MRC (`||h_r(p)||² = hr2`): `c = γ σ_r² / (ς ρ² d^(−2α) ||h_r||²)`
    /// (W), as [`SlotChannel::c`], with `γ` [`System::required_echo_snr`] (fact 16's threshold
    /// `κ/(Q sin²θ)` under a CRB requirement, where the channel is LoS and `||h_r||² = Nr`).
    pub fn sensing_threshold(&self, d_m: f64, cos: f64, hr2: f64) -> f64 {
        let sys = self.sys;
        let beta2 = sys.echo_path_gain(d_m);
        sys.required_echo_snr(cos) * sys.noise_echo_w / (beta2 * hr2)
    }

    /// Largest `||h_r||²·||h_s||²` of slot `s` over all UAV positions (fact 5's sensing gains):
    /// the [`ChannelField::max_gain`] product, or `Nr·Nt` where sensing uses the LoS parts.
    pub fn max_sensing_gain_product(&self, s: usize) -> f64 {
        if self.sensing_apart() {
            (self.sys.rx_antennas * self.sys.tx_antennas) as f64
        } else {
            self.max_gain(s, Link::TargetRx) * self.max_gain(s, Link::TargetTx)
        }
    }

    /// Largest `||h||²` of a link over all UAV positions: `(√(K/(1+K))·√N + √(1/(1+K))·||g||)²`
    /// (triangle inequality), exactly `N` for LoS. Used to bound searches.
    pub fn max_gain(&self, s: usize, link: Link) -> f64 {
        let sys = self.sys;
        let (n, k) = match link {
            Link::Device => (sys.tx_antennas, sys.rician_k_device),
            Link::TargetTx => (sys.tx_antennas, sys.rician_k_target),
            Link::TargetRx => (sys.rx_antennas, sys.rician_k_target),
        };
        match &self.scatter {
            None => n as f64,
            Some(sc) => {
                let g = match link {
                    Link::Device => &sc.device[s],
                    Link::TargetTx => &sc.target_tx[s],
                    Link::TargetRx => &sc.target_rx[s],
                };
                let v = (k / (1.0 + k)).sqrt() * (n as f64).sqrt() + (1.0 / (1.0 + k)).sqrt() * g.norm();
                v * v
            }
        }
    }
}

#[derive(Debug, Clone, Copy)]
pub enum Link {
    Device,
    TargetTx,
    TargetRx,
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// The fused pass gives exactly (bit for bit) the five separate passes, for array sizes on
    /// both sides of the re-anchoring period and Nr both below and above Nt.
    #[test]
    fn fused_steering_products_equal_separate_passes() {
        let mut rng = ChaCha20Rng::seed_from_u64(9);
        for &(nt, nr) in &[(1, 1), (4, 8), (16, 8), (33, 2), (64, 65), (100, 64)] {
            let mut draw = |n: usize| CVec::from_iterator(n, (0..n).map(|_| C64::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0))));
            let (gd, ge, gr) = (draw(nt), draw(nt), draw(nr));
            let (td, te) = (rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0));
            let fused = steer_dots(td, te, &gd, &ge, &gr);
            let separate = [steer_dot(td, &gd), steer_dot(td, &ge), steer_dot(te, &gd), steer_dot(te, &ge), steer_dot(te, &gr)];
            assert_eq!(fused, separate, "Nt = {nt}, Nr = {nr}");
        }
    }
}

#[cfg(test)]
mod slope_tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// `ChannelField::slopes` against central differences of the channel vectors and scalars
    /// that `ChannelField::at` forms (step 1e-4 m, 1e-6 relative to the largest product): the
    /// products `(∂h_X/∂q_k)ᴴh_Y` over `(h_d, h_e, h_s)` and the logarithmic slopes of `a`, `b`
    /// and `c`, with LoS channels under a rate and under a CRB limit and with Rician channels
    /// under a CRB limit (sensing apart). Rician channels with sensing through `h_e` have none.
    #[test]
    fn channel_slopes_match_differences_of_the_channels() {
        let cases = [
            r#"{"channel": {"model": "los"}, "sensing": {"min_rate_bps_hz": 5}}"#,
            r#"{"channel": {"model": "los"}, "sensing": {"max_angle_crb_deg": 0.01}}"#,
            r#"{"sensing": {"max_angle_crb_deg": 0.01}}"#,
        ];
        let mut rng = ChaCha20Rng::seed_from_u64(32);
        for case in cases {
            let sc = crate::model::parse_scenario(case).expect("valid");
            let sys = System::new(&sc);
            let field = ChannelField::new(&sys);
            for _ in 0..40 {
                let s = rng.random_range(0..sys.slots);
                let q = [rng.random_range(-50.0..150.0), rng.random_range(-50.0..50.0)];
                let slopes = field.slopes(s, q).expect("slopes exist here");
                let vectors = |ch: &SlotChannel| [ch.h_d.clone(), ch.h_e.clone(), ch.h_s().clone()];
                let held = vectors(&field.at(s, q));
                let h = 1e-4;
                for k in 0..2 {
                    let mut step = [0.0; 2];
                    step[k] = h;
                    let (plus, minus) = (field.at(s, [q[0] + step[0], q[1] + step[1]]), field.at(s, [q[0] - step[0], q[1] - step[1]]));
                    let (vp, vm) = (vectors(&plus), vectors(&minus));
                    let size = held.iter().map(|v| v.norm_squared()).fold(0.0, f64::max);
                    for x in 0..3 {
                        let moving = (&vp[x] - &vm[x]) / C64::from(2.0 * h);
                        for (y, held_y) in held.iter().enumerate() {
                            let expected = moving.dotc(held_y);
                            let error = (slopes.products[k][x][y] - expected).norm();
                            assert!(error <= 1e-6 * size, "{case}: slot {s} at {q:?}, axis {k}, ({x}, {y}): {} against {expected}", slopes.products[k][x][y]);
                        }
                    }
                    let log_slope = |f: fn(&SlotChannel) -> f64| (f(&plus).ln() - f(&minus).ln()) / (2.0 * h);
                    for (name, got, expected) in [("a", slopes.log_a[k], log_slope(|c| c.a)), ("b", slopes.log_b[k], log_slope(|c| c.b)), ("c", slopes.log_c[k], log_slope(|c| c.c))] {
                        assert!((got - expected).abs() <= 1e-6 * expected.abs().max(1e-3), "{case}: slot {s} at {q:?}, axis {k}: ∂ln {name} {got} against {expected}");
                    }
                }
            }
        }
        let sc = crate::model::parse_scenario(r#"{"sensing": {"min_rate_bps_hz": 5}}"#).expect("valid");
        let sys = System::new(&sc);
        assert!(ChannelField::new(&sys).slopes(1, [0.0, 0.0]).is_none(), "Rician channels with sensing through h_e have no slopes here");
    }
}
