//! Real `isac-uav` processes for the multi-replica tests.
//!
//! `ISAC_UAV_TEST_BIN` runs another build of the binary (e.g. an older one, to see a fault test
//! fail before its fix); by default the one Cargo built for these tests.

#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The binary under test.
pub fn binary() -> String {
    std::env::var("ISAC_UAV_TEST_BIN").unwrap_or_else(|_| env!("CARGO_BIN_EXE_isac-uav").to_string())
}

/// Spawn `command` (an `isac-uav serve` or `worker`: stdin closed, stdout read, stderr dropped)
/// and wait up to `limit` for the address it prints; the child and its base URL. A child that
/// prints none is killed.
pub fn spawn_listening(mut command: Command, limit: Duration) -> (Child, String) {
    let mut child = command.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::null()).spawn().expect("spawn isac-uav");
    let stdout = child.stdout.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        // Only the first lines matter; keep draining so the child never blocks on stdout.
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if let Some(addr) = line.strip_prefix("listening on ") {
                let _ = tx.send(addr.trim().to_string());
            }
        }
    });
    match rx.recv_timeout(limit) {
        Ok(addr) => (child, format!("http://{addr}")),
        Err(_) => {
            let _ = child.kill();
            let _ = child.wait();
            panic!("isac-uav did not print its address within {limit:?}");
        }
    }
}

/// One `isac-uav serve` (or `worker`) process.
pub struct Replica {
    pub child: Child,
    pub base: String,
}

/// How to start a replica.
pub struct Launch<'a> {
    pub command: &'a [&'a str],
    pub url: &'a str,
    pub args: &'a [&'a str],
    pub env: &'a [(&'a str, &'a str)],
}

impl Replica {
    /// `serve` on `url` with (unless `extra` says otherwise) a 2 s lease, a queue of 400 open to
    /// one client, and 0.5 s of grace.
    pub fn start(url: &str, extra: &[&str]) -> Replica {
        Replica::start_as(&["serve", "--addr", "127.0.0.1:0"], url, extra)
    }

    pub fn start_as(command: &[&str], url: &str, extra: &[&str]) -> Replica {
        Replica::launch(Launch { command, url, args: extra, env: &[] })
    }

    pub fn launch(l: Launch<'_>) -> Replica {
        // Defaults the caller's own flags replace (clap refuses a flag given twice).
        let defaults =
            [("--lease-s", "2"), ("--queue-capacity", "400"), ("--client-queue-share", "1"), ("--shutdown-grace-s", "0.5")];
        let mut args: Vec<&str> = vec!["--database-url", l.url];
        for (flag, value) in defaults {
            if !l.args.contains(&flag) {
                args.extend([flag, value]);
            }
        }
        let mut command = Command::new(binary());
        command.args(l.command).args(&args).args(l.args).env("RUST_LOG", "warn").envs(l.env.iter().copied());
        let (child, base) = spawn_listening(command, Duration::from_secs(60));
        Replica { child, base }
    }

    pub fn pid(&self) -> String {
        self.child.id().to_string()
    }

    pub fn signal(&self, sig: &str) {
        let ok = Command::new("kill").args([&format!("-{sig}"), &self.pid()]).status().map(|s| s.success());
        assert!(matches!(ok, Ok(true)), "kill -{sig} {}", self.pid());
    }

    pub fn kill9(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// SIGTERM, then wait (bounded) for the exit; how long it took.
    pub fn sigterm(&mut self) -> Duration {
        let started = Instant::now();
        self.signal("TERM");
        self.wait_exit(Duration::from_secs(20));
        started.elapsed()
    }

    pub fn wait_exit(&mut self, within: Duration) {
        let deadline = Instant::now() + within;
        loop {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            assert!(Instant::now() < deadline, "replica did not exit within {within:?}");
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

impl Drop for Replica {
    fn drop(&mut self) {
        // A stopped process cannot die of SIGKILL until it is continued.
        let _ = Command::new("kill").args(["-CONT", &self.child.id().to_string()]).stderr(Stdio::null()).status();
        self.kill9();
    }
}

/// A gauge or counter of a Prometheus text exposition (0 if absent).
pub fn gauge(metrics: &str, name: &str) -> u64 {
    metrics
        .lines()
        .find_map(|l| l.strip_prefix(name).and_then(|v| v.strip_prefix(' ')))
        .and_then(|v| v.trim().parse::<f64>().ok())
        .map(|v| v as u64)
        .unwrap_or(0)
}
