//! The link between the car's uplink and the trainer, as a TCP proxy on loopback that the
//! soak controls: it stands for the WiFi, which drops, lags and slows down.

use std::io::{ErrorKind, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::mpsc::{self, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};

/// How often the pumps look at the link's state.
const POLL: Duration = Duration::from_millis(100);

/// What the link does now.
#[derive(Debug, Clone, Copy, Default)]
struct LinkState {
    /// Connections are refused, and the open ones were closed.
    cut: bool,
    /// Bumped by each cut: the pumps of older connections stop.
    generation: u64,
    /// Added to every byte's way through.
    delay: Duration,
    /// The most bytes a second each way; `None`, as fast as loopback.
    bytes_per_s: Option<u64>,
}

/// The proxy: listens on a port of its own, forwards each connection to the trainer.
pub struct Proxy {
    state: Arc<Mutex<LinkState>>,
    target: Arc<Mutex<Option<SocketAddr>>>,
    port: u16,
}

impl Proxy {
    /// Listens on a free port of 127.0.0.1; connections wait for [`Proxy::forward_to`].
    pub fn start() -> Result<Proxy> {
        let listener =
            TcpListener::bind("127.0.0.1:0").context("cannot listen for the link's proxy")?;
        let port = listener.local_addr()?.port();
        let proxy = Proxy {
            state: Arc::default(),
            target: Arc::default(),
            port,
        };
        let (state, target) = (proxy.state.clone(), proxy.target.clone());
        std::thread::Builder::new()
            .name("link-proxy".into())
            .spawn(move || {
                for car in listener.incoming().flatten() {
                    let link = *lock(&state);
                    let Some(to) = *lock(&target) else { continue };
                    if link.cut {
                        continue;
                    }
                    match TcpStream::connect_timeout(&to, Duration::from_secs(2)) {
                        Ok(trainer) => connect(car, trainer, link.generation, &state),
                        Err(e) => tracing::debug!("the trainer refused the proxy: {e}"),
                    }
                }
            })?;
        Ok(proxy)
    }

    pub fn port(&self) -> u16 {
        self.port
    }

    pub fn forward_to(&self, trainer: SocketAddr) {
        *lock(&self.target) = Some(trainer);
    }

    /// Cuts the link (`true`: open connections close, new ones are refused) or restores it.
    pub fn cut(&self, cut: bool) {
        let mut s = lock(&self.state);
        if cut && !s.cut {
            s.generation += 1;
        }
        s.cut = cut;
    }

    pub fn delay(&self, delay: Duration) {
        lock(&self.state).delay = delay;
    }

    pub fn throttle(&self, bytes_per_s: Option<u64>) {
        lock(&self.state).bytes_per_s = bytes_per_s;
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Pumps both ways between `car` and `trainer` until either closes or the link is cut.
fn connect(car: TcpStream, trainer: TcpStream, generation: u64, state: &Arc<Mutex<LinkState>>) {
    let pair = || -> std::io::Result<_> {
        Ok([
            (car.try_clone()?, trainer.try_clone()?),
            (trainer.try_clone()?, car.try_clone()?),
        ])
    };
    let Ok(ways) = pair() else { return };
    for (from, to) in ways {
        let state = state.clone();
        let _ = std::thread::Builder::new()
            .name("link-pump".into())
            .spawn(move || pump(from, to, generation, &state));
    }
}

/// One way: a reader that stamps each chunk, and a writer that holds it until its delay is
/// over and paces it to the throttle.
fn pump(mut from: TcpStream, to: TcpStream, generation: u64, state: &Arc<Mutex<LinkState>>) {
    let live = move |state: &Arc<Mutex<LinkState>>| {
        let s = lock(state);
        !s.cut && s.generation == generation
    };
    let (tx, rx) = mpsc::channel::<(Instant, Vec<u8>)>();
    let writer_state = state.clone();
    let mut out = match to.try_clone() {
        Ok(out) => out,
        Err(_) => return,
    };
    let writer = std::thread::Builder::new()
        .name("link-pump".into())
        .spawn(move || {
            loop {
                match rx.recv_timeout(POLL) {
                    Ok((read_at, chunk)) => {
                        let link = *lock(&writer_state);
                        if link.cut || link.generation != generation {
                            break;
                        }
                        let due = read_at + link.delay;
                        std::thread::sleep(due.saturating_duration_since(Instant::now()));
                        if out.write_all(&chunk).is_err() {
                            break;
                        }
                        if let Some(rate) = link.bytes_per_s {
                            std::thread::sleep(Duration::from_secs_f64(
                                chunk.len() as f64 / rate.max(1) as f64,
                            ));
                        }
                    }
                    Err(RecvTimeoutError::Timeout) if live(&writer_state) => {}
                    Err(_) => break,
                }
            }
            let _ = out.shutdown(Shutdown::Both);
        });
    if from.set_read_timeout(Some(POLL)).is_err() || writer.is_err() {
        return;
    }
    let mut buf = vec![0u8; 16 << 10];
    while live(state) {
        match from.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => {
                if tx.send((Instant::now(), buf[..n].to_vec())).is_err() {
                    break;
                }
            }
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {}
            Err(_) => break,
        }
    }
    drop(tx);
    let _ = from.shutdown(Shutdown::Both);
    let _ = to.shutdown(Shutdown::Both);
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Bytes go through; a cut closes the connection and refuses new ones until restored;
    /// a delay holds them back.
    #[test]
    fn the_proxy_forwards_cuts_and_delays() {
        let server = TcpListener::bind("127.0.0.1:0").unwrap();
        let proxy = Proxy::start().unwrap();
        proxy.forward_to(server.local_addr().unwrap());
        let echo = std::thread::spawn(move || {
            for s in server.incoming().take(2) {
                let mut s = s.unwrap();
                let mut buf = [0u8; 64];
                while let Ok(n) = s.read(&mut buf) {
                    if n == 0 || s.write_all(&buf[..n]).is_err() {
                        break;
                    }
                }
            }
        });
        let addr = ("127.0.0.1", proxy.port());
        let mut c = TcpStream::connect(addr).unwrap();
        c.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        let mut buf = [0u8; 5];
        c.write_all(b"hello").unwrap();
        c.read_exact(&mut buf).unwrap();
        assert_eq!(&buf, b"hello");

        proxy.cut(true);
        let mut rest = Vec::new();
        assert_eq!(
            c.read_to_end(&mut rest).unwrap_or(0),
            0,
            "the cut closes it"
        );
        let mut refused = TcpStream::connect(addr).unwrap();
        refused
            .set_read_timeout(Some(Duration::from_secs(10)))
            .unwrap();
        assert_eq!(refused.read(&mut buf).unwrap_or(0), 0, "refused while cut");

        proxy.cut(false);
        proxy.delay(Duration::from_millis(300));
        let mut c = TcpStream::connect(addr).unwrap();
        c.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        let sent = Instant::now();
        c.write_all(b"again").unwrap();
        c.read_exact(&mut buf).unwrap();
        assert_eq!(&buf, b"again");
        // Both ways delayed.
        assert!(sent.elapsed() >= Duration::from_millis(600));
        drop(c);
        echo.join().unwrap();
    }
}
