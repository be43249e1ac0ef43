//! A service's address as the namespaced workers reach it: a TCP relay listening on
//! [`crate::netlab::SERVICES`] that passes each connection on to the service on loopback
//! (PostgreSQL and moto listen on 127.0.0.1, which a namespace cannot reach).
//!
//! The relay can also stand for the service going down: [`Relay::stop`] closes its listener,
//! so new connections are refused, and cuts every open one, as a crashed server's kernel
//! would; [`Relay::start_again`] listens on the same port again. That is how the S3 outage is
//! made: moto keeps its objects only in memory, so stopping its process would lose them,
//! which no real S3 does; behind a stopped relay moto keeps them, and the workers see what
//! they would see of a server that is down.

use std::collections::HashMap;
use std::io::ErrorKind;
use std::net::{Ipv4Addr, Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

/// What the accepting thread and the test share.
struct State {
    /// Whether connections are accepted (and kept).
    open: AtomicBool,
    /// The relay is being dropped.
    closing: AtomicBool,
    /// Both sockets of every open connection, by number (each pipe removes its own when it
    /// ends, so that its sockets close).
    connections: Mutex<HashMap<u64, (TcpStream, TcpStream)>>,
    /// Connections accepted so far.
    accepted: AtomicU64,
}

/// A TCP relay from an address of the services to a service on loopback.
pub(crate) struct Relay {
    address: SocketAddr,
    upstream: SocketAddr,
    state: Arc<State>,
    acceptor: Mutex<Option<JoinHandle<()>>>,
}

impl Relay {
    /// Relays a free port of `host` to `upstream`.
    pub(crate) fn start(host: Ipv4Addr, upstream: SocketAddr) -> std::io::Result<Relay> {
        let listener = TcpListener::bind((host, 0))?;
        let relay = Relay {
            address: listener.local_addr()?,
            upstream,
            state: Arc::new(State {
                open: AtomicBool::new(true),
                closing: AtomicBool::new(false),
                connections: Mutex::new(HashMap::new()),
                accepted: AtomicU64::new(0),
            }),
            acceptor: Mutex::new(None),
        };
        relay.accept_on(listener)?;
        Ok(relay)
    }

    /// Where the relay listens.
    pub(crate) fn address(&self) -> SocketAddr {
        self.address
    }

    /// Connections accepted so far.
    pub(crate) fn accepted(&self) -> u64 {
        self.state.accepted.load(Ordering::Relaxed)
    }

    /// The service goes down: the listener closes (new connections are refused) and every
    /// open connection is cut.
    pub(crate) fn stop(&self) {
        self.state.open.store(false, Ordering::Relaxed);
        if let Some(acceptor) = self.acceptor.lock().unwrap().take() {
            let _ = acceptor.join();
        }
        cut_all(&self.state);
    }

    /// The service is back, on the same address.
    pub(crate) fn start_again(&self) -> std::io::Result<()> {
        // std sets SO_REUSEADDR on Unix, so the port is free again at once.
        let listener = TcpListener::bind(self.address)?;
        self.state.open.store(true, Ordering::Relaxed);
        self.accept_on(listener)
    }

    fn accept_on(&self, listener: TcpListener) -> std::io::Result<()> {
        // Non-blocking, so that the thread sees `stop` within a poll period.
        listener.set_nonblocking(true)?;
        let (state, upstream) = (Arc::clone(&self.state), self.upstream);
        let thread = std::thread::spawn(move || {
            while state.open.load(Ordering::Relaxed) && !state.closing.load(Ordering::Relaxed) {
                match listener.accept() {
                    Ok((client, _)) => {
                        let number = state.accepted.fetch_add(1, Ordering::Relaxed);
                        relay_one(&state, number, client, upstream);
                    }
                    Err(e) if e.kind() == ErrorKind::WouldBlock => {
                        std::thread::sleep(Duration::from_millis(20));
                    }
                    Err(_) => std::thread::sleep(Duration::from_millis(20)),
                }
            }
        });
        *self.acceptor.lock().unwrap() = Some(thread);
        Ok(())
    }
}

impl Drop for Relay {
    fn drop(&mut self) {
        self.state.closing.store(true, Ordering::Relaxed);
        self.stop();
    }
}

/// Joins `client` to a fresh connection to `upstream`, one thread per direction; a service
/// that does not answer closes the client's connection at once, as a refusal would.
fn relay_one(state: &Arc<State>, number: u64, client: TcpStream, upstream: SocketAddr) {
    let _ = client.set_nonblocking(false);
    let Ok(server) = TcpStream::connect_timeout(&upstream, Duration::from_secs(2)) else {
        let _ = client.shutdown(Shutdown::Both);
        return;
    };
    let _ = client.set_nodelay(true);
    let _ = server.set_nodelay(true);
    let clones = (|| {
        let kept = (client.try_clone()?, server.try_clone()?);
        Ok::<_, std::io::Error>((kept, client.try_clone()?, server.try_clone()?))
    })();
    let Ok((kept, client_copy, server_copy)) = clones else {
        return;
    };
    state.connections.lock().unwrap().insert(number, kept);
    pipe(state, number, client, server_copy);
    pipe(state, number, server, client_copy);
}

/// Copies `from` to `to` on a thread of its own until either side ends, then ends both and
/// forgets connection `number`.
fn pipe(state: &Arc<State>, number: u64, mut from: TcpStream, mut to: TcpStream) {
    let state = Arc::clone(state);
    std::thread::spawn(move || {
        let _ = std::io::copy(&mut from, &mut to);
        let _ = from.shutdown(Shutdown::Both);
        let _ = to.shutdown(Shutdown::Both);
        state.connections.lock().unwrap().remove(&number);
    });
}

/// Cuts every relayed connection: both sides see it end mid-conversation.
fn cut_all(state: &State) {
    for (_, (client, server)) in state.connections.lock().unwrap().drain() {
        let _ = client.shutdown(Shutdown::Both);
        let _ = server.shutdown(Shutdown::Both);
    }
}
