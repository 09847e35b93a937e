//! A TCP proxy the test controls, between replicas and PostgreSQL: `cut` drops every open
//! connection and refuses new ones (the process on the other side keeps running, its store is
//! just gone), `blackhole` stops forwarding without closing anything (a partition: open
//! connections and new ones get no answer), `restore` lets connections through again (a
//! black-holed connection then resumes with every byte, in order). Loopback only. `refused`
//! counts the connections refused while cut: a test orders its steps by them (the process on
//! the other side has tried the store since) rather than by sleeping.

#![allow(dead_code)]

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::watch;
use tokio::task::AbortHandle;

pub struct Proxy {
    pub addr: SocketAddr,
    cut: Arc<AtomicBool>,
    refused: Arc<AtomicUsize>,
    /// `true` while black-holed.
    hole: watch::Sender<bool>,
    links: Arc<Mutex<Vec<AbortHandle>>>,
    accept: AbortHandle,
}

impl Proxy {
    /// Listen on 127.0.0.1:0 and forward to `target`. Needs a running tokio runtime.
    pub async fn start(target: SocketAddr) -> Proxy {
        let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind the proxy");
        let addr = listener.local_addr().unwrap();
        let cut = Arc::new(AtomicBool::new(false));
        let refused = Arc::new(AtomicUsize::new(0));
        let (hole, hole_rx) = watch::channel(false);
        let links: Arc<Mutex<Vec<AbortHandle>>> = Arc::default();
        let (c, r, l) = (cut.clone(), refused.clone(), links.clone());
        let accept = tokio::spawn(async move {
            loop {
                let Ok((inbound, _)) = listener.accept().await else { continue };
                if c.load(Ordering::SeqCst) {
                    drop(inbound); // refused: closed at once
                    r.fetch_add(1, Ordering::SeqCst);
                    continue;
                }
                let mut hole = hole_rx.clone();
                let link = tokio::spawn(async move {
                    // A connection made into the black hole waits, unanswered, until it lifts.
                    if hole.wait_for(|h| !*h).await.is_err() {
                        return;
                    }
                    if let Ok(outbound) = TcpStream::connect(target).await {
                        let (ri, wi) = inbound.into_split();
                        let (ro, wo) = outbound.into_split();
                        tokio::join!(pump(ri, wo, hole.clone()), pump(ro, wi, hole));
                    }
                });
                let mut links = l.lock().unwrap();
                links.retain(|h| !h.is_finished());
                links.push(link.abort_handle());
            }
        })
        .abort_handle();
        Proxy { addr, cut, refused, hole, links, accept }
    }

    /// Drop every connection and refuse new ones.
    pub fn cut(&self) {
        self.cut.store(true, Ordering::SeqCst);
        for link in self.links.lock().unwrap().drain(..) {
            link.abort();
        }
    }

    /// Connections refused while cut, since the start.
    pub fn refused(&self) -> usize {
        self.refused.load(Ordering::SeqCst)
    }

    /// Stop forwarding, closing nothing: every byte either way waits in the proxy.
    pub fn blackhole(&self) {
        self.hole.send_replace(true);
    }

    pub fn restore(&self) {
        self.cut.store(false, Ordering::SeqCst);
        self.hole.send_replace(false);
    }
}

impl Drop for Proxy {
    fn drop(&mut self) {
        self.accept.abort();
        for link in self.links.lock().unwrap().drain(..) {
            link.abort();
        }
    }
}

/// Copy `from` to `to`, holding every byte while the hole is open (and reading nothing more).
async fn pump(mut from: tokio::net::tcp::OwnedReadHalf, mut to: tokio::net::tcp::OwnedWriteHalf, mut hole: watch::Receiver<bool>) {
    let mut buf = vec![0u8; 64 * 1024];
    loop {
        if hole.wait_for(|h| !*h).await.is_err() {
            return;
        }
        let read = tokio::select! {
            r = from.read(&mut buf) => Some(r),
            _ = hole.wait_for(|h| *h) => None,
        };
        let n = match read {
            None => continue,
            Some(Ok(0)) | Some(Err(_)) => {
                let _ = to.shutdown().await;
                return;
            }
            Some(Ok(n)) => n,
        };
        if hole.wait_for(|h| !*h).await.is_err() || to.write_all(&buf[..n]).await.is_err() {
            return;
        }
    }
}
