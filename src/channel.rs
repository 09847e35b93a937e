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

/// The Rician scatter components `g ~ CN(0, I)` of every slot and link, drawn once from the
/// seed. Each link has its own ChaCha20 stream (device 0, target-tx 1, target-rx 2) read slot
/// by slot, each entry as `(re, im)` standard normals scaled by `1/√2`; so the draws do not
/// depend on the trajectory and are identical on every machine.
#[derive(Debug, Clone)]
pub struct Scatter {
    pub device: Vec<CVec>,
    pub target_tx: Vec<CVec>,
    pub target_rx: Vec<CVec>,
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
            device: stream(0, sys.tx_antennas),
            target_tx: stream(1, sys.tx_antennas),
            target_rx: stream(2, sys.rx_antennas),
        })
    }
}

/// The channel field of a scenario: gives every slot's vectors at any UAV position.
#[derive(Debug, Clone)]
pub struct ChannelField<'a> {
    pub sys: &'a System,
    scatter: Option<Scatter>,
}

/// One slot's channels at one UAV position, with the scalars of MODEL.md §2–3.
#[derive(Debug, Clone)]
pub struct SlotChannel {
    pub h_d: CVec,
    pub h_e: CVec,
    pub h_r: CVec,
    /// 3-D distances in m.
    pub dist_device_m: f64,
    pub dist_target_m: f64,
    /// `a = ρ d_d^−κ / σ_d²` (1/W).
    pub a: f64,
    /// `b = ρ d_e^−κ / σ_e²` (1/W).
    pub b: f64,
    /// `|β|² = ς ρ² d_e^(−2α)`.
    pub beta2: f64,
    /// Sensing threshold on `|h_eᴴw|²` with MRC: `c = γ_min σ_r² / (|β|² ||h_r||²)` (W).
    pub c: f64,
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
        ChannelField { sys, scatter: Scatter::draw(sys) }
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
        let scalars = self.scalars(dd, de, h_r.norm_squared());
        SlotChannel { h_d, h_e, h_r, dist_device_m: dd, dist_target_m: de, ..scalars }
    }

    fn scalars(&self, dd: f64, de: f64, hr2: f64) -> SlotChannel {
        let sys = self.sys;
        let a = sys.ref_gain * dd.powf(-sys.kappa) / sys.noise_device_w;
        let b = sys.ref_gain * de.powf(-sys.kappa) / sys.noise_eve_w;
        let beta2 = sys.reflection_gain * sys.ref_gain * sys.ref_gain * de.powf(-2.0 * sys.alpha);
        let c = sys.min_echo_snr * sys.noise_echo_w / (beta2 * hr2);
        SlotChannel {
            h_d: CVec::zeros(0),
            h_e: CVec::zeros(0),
            h_r: CVec::zeros(0),
            dist_device_m: dd,
            dist_target_m: de,
            a,
            b,
            beta2,
            c,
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
