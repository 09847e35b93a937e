//! What the integration tests share: the server on 127.0.0.1:0 (`spawn_app`), a temp dir, a
//! throwaway PostgreSQL cluster (`pg`), the browser (`webdriver`), the TCP proxy that cuts a
//! replica off (`proxy`), `isac-uav` processes (`replica`), jobs over HTTP (`jobs`) and the
//! property tests' fixed seed (`seeded`).

#![allow(dead_code)]

pub mod jobs;
pub mod pg;
pub mod proxy;
pub mod replica;
pub mod seeded;
pub mod webdriver;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use isac_uav::service::{self, Config, Server};
use reqwest::Client;

/// A fresh directory under the system temp dir, removed on drop. Its name carries the process
/// id, a counter and the clock's nanoseconds, so tests running side by side, and runs one after
/// another, never share one.
pub struct TempDir(PathBuf);

impl TempDir {
    pub fn new(tag: &str) -> TempDir {
        static N: AtomicUsize = AtomicUsize::new(0);
        let n = N.fetch_add(1, Ordering::SeqCst);
        let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos();
        let dir = std::env::temp_dir().join(format!("isac-uav-{tag}-{}-{n}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        TempDir(dir)
    }

    pub fn path(&self) -> &str {
        self.0.to_str().unwrap()
    }

    pub fn dir(&self) -> &Path {
        &self.0
    }

    pub fn join(&self, name: impl AsRef<Path>) -> PathBuf {
        self.0.join(name)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// An in-memory server: 2 workers, 64 places in the queue.
pub fn config() -> Config {
    Config { addr: "127.0.0.1:0".into(), workers: 2, queue_capacity: 64, ..Config::default() }
}

/// A server on the SQLite store in `data_dir`: 1 worker, 16 places in the queue.
pub fn config_in(data_dir: &str) -> Config {
    Config { addr: "127.0.0.1:0".into(), workers: 1, queue_capacity: 16, data_dir: data_dir.into(), ..Config::default() }
}

/// The server of `cfg` on 127.0.0.1:0, a client, and the server's base URL.
pub async fn spawn_app(cfg: Config) -> (Server, Client, String) {
    let server = service::spawn(cfg).await.expect("server starts");
    let base = server.url();
    (server, jobs::client(), base)
}

/// The validation errors of `text`, which must be a scenario that parses but does not validate.
pub fn scenario_errors(text: &str) -> Vec<isac_uav::model::FieldError> {
    match isac_uav::model::parse_scenario(text) {
        Err(isac_uav::model::ScenarioError::Invalid(e)) => e,
        other => panic!("expected validation errors for {text}, got {other:?}"),
    }
}

/// The SNRs of MODEL.md §1–2 in slot `s` at `q`, re-derived from the channel `ch`, the transmit
/// beam `w` and the receive beam `u`, for a device at `device` with noise `device_noise_w`:
/// `(device, eavesdropper, echo)`. The tests check the solver's reported rates against them.
#[allow(clippy::too_many_arguments)]
pub fn snrs(
    sys: &isac_uav::model::System,
    s: usize,
    q: isac_uav::model::Point2,
    device: isac_uav::model::Point2,
    device_noise_w: f64,
    ch: &isac_uav::channel::SlotChannel,
    w: &isac_uav::channel::CVec,
    u: &isac_uav::channel::CVec,
) -> (f64, f64, f64) {
    let dd = ((q[0] - device[0]).powi(2) + (q[1] - device[1]).powi(2) + sys.altitude_m.powi(2)).sqrt();
    let de = ((q[0] - sys.target_m[s][0]).powi(2) + (q[1] - sys.target_m[s][1]).powi(2) + sys.altitude_m.powi(2)).sqrt();
    let gd = sys.ref_gain * dd.powf(-sys.kappa) * ch.h_d.dotc(w).norm_sqr() / device_noise_w;
    let ge = sys.ref_gain * de.powf(-sys.kappa) * ch.h_e.dotc(w).norm_sqr() / sys.noise_eve_w;
    let beta2 = sys.reflection_gain * sys.ref_gain.powi(2) * de.powf(-2.0 * sys.alpha);
    let gs = beta2 * u.dotc(&ch.h_r).norm_sqr() * ch.h_e.dotc(w).norm_sqr() / (sys.noise_echo_w * u.norm_squared());
    (gd, ge, gs)
}
