//! A minimal W3C WebDriver client over reqwest (already a dev-dependency), driving the system
//! Chromium through Debian's `chromedriver`. Only what the dashboard tests need: navigate, find,
//! click, type, run a script, wait for a condition, screenshots and the browser console log.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{json, Value};

pub const CHROMIUM: &str = "/usr/bin/chromium";
pub const CHROMEDRIVER: &str = "/usr/bin/chromedriver";
const ELEMENT: &str = "element-6066-11e4-a52e-4f735466cecf";

/// Keys of the WebDriver spec.
pub const KEY_END: &str = "\u{E010}";

pub struct Browser {
    http: reqwest::Client,
    base: String,
    session: String,
    driver: Child,
    profile: std::path::PathBuf,
}

#[derive(Clone)]
pub struct Element(pub String);

fn require(path: &str, package: &str) {
    assert!(
        Path::new(path).exists(),
        "{path} is missing: the browser tests need Debian's `{package}` package \
         (apt-get install -y chromium chromium-driver)"
    );
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

impl Browser {
    /// Start chromedriver on a free loopback port and open a headless Chromium session with a
    /// fresh profile and the given window size.
    pub async fn launch(width: u32, height: u32) -> Browser {
        require(CHROMIUM, "chromium");
        require(CHROMEDRIVER, "chromium-driver");
        let port = free_port();
        let driver = Command::new(CHROMEDRIVER)
            .arg(format!("--port={port}"))
            .arg("--allowed-ips=127.0.0.1")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("start chromedriver");
        let http = reqwest::Client::builder().timeout(Duration::from_secs(60)).build().unwrap();
        let base = format!("http://127.0.0.1:{port}");
        let t0 = Instant::now();
        loop {
            if let Ok(r) = http.get(format!("{base}/status")).send().await {
                if r.status().is_success() {
                    break;
                }
            }
            assert!(t0.elapsed() < Duration::from_secs(20), "chromedriver did not start within 20 s");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let profile = std::env::temp_dir().join(format!("isac-uav-chromium-{}-{port}", std::process::id()));
        let _ = std::fs::remove_dir_all(&profile);
        let caps = json!({"capabilities": {"alwaysMatch": {
            "browserName": "chrome",
            "goog:chromeOptions": {
                "binary": CHROMIUM,
                "args": [
                    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                    "--disable-background-networking", "--disable-component-update", "--disable-sync",
                    "--disable-dev-shm-usage", "--disable-extensions", "--hide-scrollbars",
                    format!("--user-data-dir={}", profile.display()),
                    format!("--window-size={width},{height}"),
                ]
            },
            "goog:loggingPrefs": {"browser": "ALL"}
        }}});
        let resp: Value = http.post(format!("{base}/session")).json(&caps).send().await.unwrap().json().await.unwrap();
        let session = resp["value"]["sessionId"]
            .as_str()
            .unwrap_or_else(|| panic!("chromedriver refused the session: {resp}"))
            .to_string();
        let b = Browser { http, base, session, driver, profile };
        b.cmd("POST", "timeouts", json!({"script": 30000, "pageLoad": 30000, "implicit": 0})).await;
        b
    }

    async fn cmd(&self, method: &str, path: &str, body: Value) -> Value {
        let url = format!("{}/session/{}/{}", self.base, self.session, path);
        let req = match method {
            "GET" => self.http.get(url),
            "DELETE" => self.http.delete(url),
            _ => self.http.post(url).json(&body),
        };
        let v: Value = req.send().await.expect("webdriver request").json().await.expect("webdriver json");
        if let Some(err) = v["value"].get("error") {
            panic!("webdriver {method} {path}: {err}: {}", v["value"]["message"]);
        }
        v["value"].clone()
    }

    pub async fn goto(&self, url: &str) {
        self.cmd("POST", "url", json!({"url": url})).await;
    }

    pub async fn set_window(&self, width: u32, height: u32) {
        self.cmd("POST", "window/rect", json!({"width": width, "height": height})).await;
    }

    pub async fn find(&self, css: &str) -> Element {
        let v = self.cmd("POST", "element", json!({"using": "css selector", "value": css})).await;
        Element(v[ELEMENT].as_str().unwrap().to_string())
    }

    pub async fn click(&self, css: &str) {
        let e = self.find(css).await;
        self.cmd("POST", &format!("element/{}/click", e.0), json!({})).await;
    }

    pub async fn clear(&self, css: &str) {
        let e = self.find(css).await;
        self.cmd("POST", &format!("element/{}/clear", e.0), json!({})).await;
    }

    /// Type into the element (it gets the focus first, as with a user).
    pub async fn type_text(&self, css: &str, text: &str) {
        let e = self.find(css).await;
        self.cmd("POST", &format!("element/{}/value", e.0), json!({"text": text})).await;
    }

    /// Run `body` as a function body in the page; `arguments[0..]` are `args`.
    pub async fn js(&self, body: &str, args: Value) -> Value {
        self.cmd("POST", "execute/sync", json!({"script": body, "args": args})).await
    }

    /// Poll `expr` (a JS expression) until it is truthy; returns its value.
    pub async fn wait_for(&self, expr: &str, timeout: Duration, what: &str) -> Value {
        let t0 = Instant::now();
        loop {
            let v = self.js(&format!("return ({expr});"), json!([])).await;
            let truthy = match &v {
                Value::Null => false,
                Value::Bool(b) => *b,
                Value::Number(n) => n.as_f64() != Some(0.0),
                Value::String(s) => !s.is_empty(),
                _ => true,
            };
            if truthy {
                return v;
            }
            if t0.elapsed() > timeout {
                let banner = self.js("return document.querySelector('#banner').textContent", json!([])).await;
                panic!("timed out after {timeout:?} waiting for {what} (`{expr}`); banner: {banner}");
            }
            tokio::time::sleep(Duration::from_millis(40)).await;
        }
    }

    pub async fn text(&self, css: &str) -> String {
        self.js("const e = document.querySelector(arguments[0]); return e ? e.textContent : null;", json!([css]))
            .await
            .as_str()
            .unwrap_or_else(|| panic!("no element `{css}`"))
            .to_string()
    }

    pub async fn screenshot(&self, path: &Path) {
        let v = self.cmd("GET", "screenshot", json!({})).await;
        let png = base64_decode(v.as_str().unwrap());
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).unwrap();
        }
        std::fs::write(path, png).unwrap();
    }

    /// Browser console entries since the last call (`level`, `source`, `message`).
    pub async fn console(&self) -> Vec<Value> {
        match self.cmd("POST", "se/log", json!({"type": "browser"})).await {
            Value::Array(a) => a,
            other => panic!("unexpected log answer {other}"),
        }
    }

    pub async fn quit(self) {
        let _ = self.http.delete(format!("{}/session/{}", self.base, self.session)).send().await;
        drop(self);
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        // Also on a failed test: end the session (chromedriver then closes Chromium) with a plain
        // blocking request, then stop chromedriver, so no browser outlives the test.
        use std::io::{Read, Write};
        let addr = self.base.trim_start_matches("http://").to_string();
        if let Ok(mut s) = std::net::TcpStream::connect(&addr) {
            let _ = s.set_read_timeout(Some(Duration::from_secs(10)));
            let _ = write!(
                s,
                "DELETE /session/{} HTTP/1.1\r\nHost: {addr}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n",
                self.session
            );
            let mut buf = Vec::new();
            let _ = s.read_to_end(&mut buf);
        }
        let _ = self.driver.kill();
        let _ = self.driver.wait();
        let _ = std::fs::remove_dir_all(&self.profile);
    }
}

pub fn base64_decode(s: &str) -> Vec<u8> {
    let val = |c: u8| -> Option<u32> {
        Some(match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' => 62,
            b'/' => 63,
            _ => return None,
        } as u32)
    };
    let mut out = Vec::with_capacity(s.len() * 3 / 4);
    let (mut acc, mut bits) = (0u32, 0u32);
    for &c in s.as_bytes() {
        let Some(v) = val(c) else { continue };
        acc = (acc << 6) | v;
        bits += 6;
        if bits >= 8 {
            bits -= 8;
            out.push((acc >> bits) as u8);
            acc &= (1 << bits) - 1;
        }
    }
    out
}
