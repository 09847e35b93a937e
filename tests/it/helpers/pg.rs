//! A throwaway PostgreSQL cluster for tests.
//!
//! `PgCluster::start()` runs `initdb` into a fresh temp dir and starts `postgres` on
//! 127.0.0.1 at a free port (and on a unix socket in the temp dir), `trust` auth, superuser
//! `postgres`. Durability is off (`fsync=off`, `synchronous_commit=off`,
//! `full_page_writes=off`): fine for tests, never for data. As root (CI), the cluster runs as
//! the system user `isac-pg` (created if missing) through `runuser`, since PostgreSQL refuses to
//! run as root. Dropping the cluster stops it (immediate) and deletes the temp dir.
//!
//! The binaries are looked up on PATH, then in `/usr/lib/postgresql/*/bin/` (newest first), or
//! in `$PG_BIN` if set; without them `start()` panics naming the Debian package `postgresql`.

#![allow(dead_code)]

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

/// The OS user the cluster runs as when the tests run as root.
pub const PG_OS_USER: &str = "isac-pg";
/// The database superuser.
pub const PG_SUPERUSER: &str = "postgres";

const STARTUP_TIMEOUT: Duration = Duration::from_secs(30);

pub struct PgCluster {
    root: PathBuf,
    data: PathBuf,
    socket_dir: PathBuf,
    log: PathBuf,
    bin: PathBuf,
    port: u16,
    run_as: Option<String>,
    running: bool,
    databases: AtomicU32,
    /// Lines appended to the configuration (e.g. `shared_preload_libraries`).
    extra_conf: String,
}

fn find_bin_dir() -> Option<PathBuf> {
    let has = |d: &Path| {
        ["initdb", "pg_ctl", "postgres", "createdb"].iter().all(|b| d.join(b).is_file())
    };
    // A PATH entry may hold symlinks to a few of the binaries: use the dir they point into.
    let real = |d: &Path| -> Option<PathBuf> {
        let target = std::fs::canonicalize(d.join("initdb")).ok()?;
        let dir = target.parent()?.to_path_buf();
        has(&dir).then_some(dir)
    };
    if let Some(d) = std::env::var_os("PG_BIN").map(PathBuf::from) {
        if let Some(d) = real(&d) {
            return Some(d);
        }
    }
    if let Some(path) = std::env::var_os("PATH") {
        for d in std::env::split_paths(&path) {
            if let Some(d) = real(&d) {
                return Some(d);
            }
        }
    }
    let mut versions: Vec<(u32, PathBuf)> = std::fs::read_dir("/usr/lib/postgresql")
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let v: u32 = e.file_name().to_str()?.parse().ok()?;
            let bin = e.path().join("bin");
            has(&bin).then_some((v, bin))
        })
        .collect();
    versions.sort();
    versions.pop().map(|(_, b)| b)
}

fn is_root() -> bool {
    Command::new("id").arg("-u").output().map(|o| String::from_utf8_lossy(&o.stdout).trim() == "0").unwrap_or(false)
}

fn ensure_os_user() {
    let exists = Command::new("id").arg("-u").arg(PG_OS_USER).stdout(Stdio::null()).stderr(Stdio::null()).status();
    if exists.map(|s| s.success()).unwrap_or(false) {
        return;
    }
    let out = Command::new("useradd")
        .args(["--system", "--no-create-home", "--shell", "/usr/sbin/nologin", PG_OS_USER])
        .output()
        .expect("running useradd");
    // Another test process may have created it at the same moment (exit 9: exists).
    let exists_now = Command::new("id").arg("-u").arg(PG_OS_USER).stdout(Stdio::null()).status();
    assert!(
        out.status.success() || exists_now.map(|s| s.success()).unwrap_or(false),
        "useradd {PG_OS_USER} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn free_port() -> u16 {
    let l = TcpListener::bind("127.0.0.1:0").expect("binding 127.0.0.1:0");
    l.local_addr().expect("local addr").port()
}

fn check(what: &str, out: std::io::Result<Output>) -> Output {
    let out = out.unwrap_or_else(|e| panic!("{what}: cannot run: {e}"));
    assert!(
        out.status.success(),
        "{what} failed ({}):\n{}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

impl PgCluster {
    /// initdb + start; panics (naming the `postgresql` package) if the binaries are missing.
    pub fn start() -> PgCluster {
        PgCluster::start_with("")
    }

    /// [`PgCluster::start`] with `extra_conf` appended to its configuration.
    pub fn start_with(extra_conf: &str) -> PgCluster {
        let bin = find_bin_dir().unwrap_or_else(|| {
            panic!(
                "PostgreSQL server binaries (initdb, pg_ctl, postgres) not found on PATH, in $PG_BIN or in \
                 /usr/lib/postgresql/*/bin: install the Debian package `postgresql` (apt-get install -y postgresql)"
            )
        });
        static N: AtomicU32 = AtomicU32::new(0);
        let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.subsec_nanos()).unwrap_or(0);
        let root_user = is_root();
        // As root the cluster's user must reach the dir: a $TMPDIR under /root would not do.
        let tmp = if root_user { PathBuf::from("/tmp") } else { std::env::temp_dir() };
        let root = tmp.join(format!(
            "isac-pg-{}-{}-{nanos}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        std::fs::create_dir_all(&root).expect("creating the cluster's temp dir");
        let run_as = if root_user {
            ensure_os_user();
            check("chown", Command::new("chown").arg(format!("{PG_OS_USER}:")).arg(&root).output());
            Some(PG_OS_USER.to_string())
        } else {
            None
        };
        let mut cluster = PgCluster {
            data: root.join("data"),
            socket_dir: root.clone(),
            log: root.join("postgres.log"),
            root,
            bin,
            port: 0,
            run_as,
            running: false,
            databases: AtomicU32::new(0),
            extra_conf: extra_conf.to_string(),
        };
        check(
            "initdb",
            cluster
                .command("initdb")
                .arg("-D")
                .arg(&cluster.data)
                .args(["-U", PG_SUPERUSER, "--auth=trust", "--no-sync", "-E", "UTF8", "--locale=C"])
                .output(),
        );
        // A port picked free may be taken by someone else before postgres binds it: retry.
        let mut last = String::new();
        for _ in 0..5 {
            cluster.port = free_port();
            cluster.write_config();
            match cluster.try_start() {
                Ok(()) => return cluster,
                Err(e) => last = e,
            }
        }
        panic!("PostgreSQL did not start: {last}");
    }

    fn command(&self, program: &str) -> Command {
        let path = self.bin.join(program);
        let mut c = match &self.run_as {
            Some(user) => {
                let mut c = Command::new("runuser");
                c.args(["-u", user, "--"]).arg(path);
                c
            }
            None => Command::new(path),
        };
        c.current_dir(&self.root).stdin(Stdio::null());
        c
    }

    fn write_config(&self) {
        let conf = format!(
            "# isac-uav test cluster (throwaway: durability off)\n\
             port = {port}\n\
             listen_addresses = '127.0.0.1'\n\
             unix_socket_directories = '{sock}'\n\
             max_connections = 200\n\
             shared_buffers = 32MB\n\
             fsync = off\n\
             synchronous_commit = off\n\
             full_page_writes = off\n\
             log_min_messages = warning\n\
             {extra}\n",
            port = self.port,
            sock = self.socket_dir.display(),
            extra = self.extra_conf
        );
        // postgresql.auto.conf overrides postgresql.conf and is ours to rewrite.
        let path = self.data.join("postgresql.auto.conf");
        std::fs::write(&path, conf).expect("writing postgresql.auto.conf");
    }

    fn try_start(&mut self) -> Result<(), String> {
        let out = self
            .command("pg_ctl")
            .arg("-D")
            .arg(&self.data)
            .arg("-l")
            .arg(&self.log)
            .args(["-w", "-t", &STARTUP_TIMEOUT.as_secs().to_string(), "start"])
            .output()
            .map_err(|e| format!("cannot run pg_ctl: {e}"))?;
        if !out.status.success() {
            let log = std::fs::read_to_string(&self.log).unwrap_or_default();
            let tail: Vec<&str> = log.lines().rev().take(20).collect();
            let _ = self.command("pg_ctl").arg("-D").arg(&self.data).args(["-m", "immediate", "stop"]).output();
            return Err(format!(
                "pg_ctl start: {}\n{}\nlog tail:\n{}",
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr),
                tail.into_iter().rev().collect::<Vec<_>>().join("\n")
            ));
        }
        self.running = true;
        // pg_ctl -w waited for readiness; confirm TCP accepts, bounded.
        let deadline = Instant::now() + STARTUP_TIMEOUT;
        while std::net::TcpStream::connect(("127.0.0.1", self.port)).is_err() {
            if Instant::now() > deadline {
                return Err(format!("port {} never accepted connections", self.port));
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        Ok(())
    }

    /// The TCP port (127.0.0.1).
    pub fn port(&self) -> u16 {
        self.port
    }

    /// The directory of the unix socket.
    pub fn socket_dir(&self) -> &Path {
        &self.socket_dir
    }

    /// The server log (for failure messages).
    pub fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// URL of a database (TCP), whether or not it exists.
    pub fn url_for(&self, db: &str) -> String {
        format!("postgres://{PG_SUPERUSER}@127.0.0.1:{}/{db}", self.port)
    }

    /// Key-value connection string of a database over the unix socket.
    pub fn socket_url_for(&self, db: &str) -> String {
        format!("host={} port={} user={PG_SUPERUSER} dbname={db}", self.socket_dir.display(), self.port)
    }

    /// Create a database; returns its TCP URL.
    pub fn create_database(&self, name: &str) -> String {
        assert!(self.running, "create_database on a stopped cluster");
        check(
            "createdb",
            Command::new(self.bin.join("createdb"))
                .args(["-h", "127.0.0.1", "-p", &self.port.to_string(), "-U", PG_SUPERUSER, name])
                .stdin(Stdio::null())
                .output(),
        );
        self.url_for(name)
    }

    /// A fresh, empty database (`t1`, `t2`, …); returns its TCP URL.
    pub fn url(&self) -> String {
        let n = self.databases.fetch_add(1, Ordering::Relaxed) + 1;
        self.create_database(&format!("t{n}"))
    }

    /// Fast shutdown (sessions are terminated with `admin_shutdown`), waiting until it is down.
    pub fn stop(&mut self) {
        if !self.running {
            return;
        }
        check(
            "pg_ctl stop",
            self.command("pg_ctl")
                .arg("-D")
                .arg(&self.data)
                .args(["-m", "fast", "-w", "-t", &STARTUP_TIMEOUT.as_secs().to_string(), "stop"])
                .output(),
        );
        self.running = false;
    }

    /// Start again on the same data dir and port.
    pub fn start_again(&mut self) {
        if self.running {
            return;
        }
        if let Err(e) = self.try_start() {
            panic!("PostgreSQL did not start again: {e}");
        }
    }

    pub fn is_running(&self) -> bool {
        self.running
    }

    /// The server's main process (from `postmaster.pid`), while it runs.
    pub fn postmaster_pid(&self) -> Option<u32> {
        let text = std::fs::read_to_string(self.data.join("postmaster.pid")).ok()?;
        text.lines().next()?.trim().parse().ok()
    }
}

impl Drop for PgCluster {
    fn drop(&mut self) {
        if self.running {
            let _ = self.command("pg_ctl").arg("-D").arg(&self.data).args(["-m", "immediate", "-w", "stop"]).output();
            self.running = false;
        }
        let _ = std::fs::remove_dir_all(&self.root);
    }
}
