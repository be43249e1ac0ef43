//! Network faults for fleet tests: processes in network namespaces of the test's own, each
//! namespace joined to the test's (root) namespace by a point-to-point link whose packets
//! pass through the test process, which delays, drops or blocks them as the test says.
//!
//! Why not `tc qdisc … netem`: the kernel these tests run on is built without it
//! (`CONFIG_NET_SCH_NETEM` is not set: `tc` answers "Specified qdisc kind is unknown"), and
//! without `sch_fq`, which BPF's departure times would need. What it has is TUN
//! (`CONFIG_TUN`): a TUN device hands each IP packet its kernel routes to it to a file
//! descriptor, and a packet written there is received as if from a wire. So each link is two
//! TUN devices, one in the namespace and one in the root namespace, and two threads here per
//! direction carry packets from one to the other: the kernels on both sides run their own
//! TCP, and see the link's latency and loss as they would a real network's, retransmitting
//! and backing off. Loss is drawn from a seeded generator, so a failing run replays.
//!
//! Addresses: the services the workers reach (relays to PostgreSQL and S3, see
//! [`crate::relay`]) listen on [`SERVICES`], 198.18.0.1, the root namespace's end of every
//! link; a namespace's end is 198.19.x.y. Both lie in 198.18.0.0/15, which RFC 2544 reserves
//! for benchmarking network devices, so no real network is reached or shadowed: traffic goes
//! only between the test's own namespaces. Needs root, `ip` (iproute2) and `/dev/net/tun`;
//! without them [`Link::create`] says so and the test is skipped, or fails under
//! `KERB_REQUIRE_SERVICES`.

use crate::seeded::SplitMix;
use kerb_service::testing::needed;
use std::collections::BTreeSet;
use std::fs::File;
use std::io::{Read, Write};
use std::net::Ipv4Addr;
use std::os::fd::{AsRawFd, RawFd};
use std::os::unix::process::CommandExt;
use std::process::Command;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// The root namespace's end of every link, where the workers' services listen.
pub(crate) const SERVICES: Ipv4Addr = Ipv4Addr::new(198, 18, 0, 1);

/// What a link does to the packets it carries; the default passes them untouched.
#[derive(Clone, Debug, Default)]
pub(crate) struct Impairment {
    /// Added to every packet, each way (so a round trip takes twice this longer).
    pub delay: Duration,
    /// The chance that a packet is dropped, each way.
    pub loss: f64,
    /// Ports of [`SERVICES`] whose packets are all dropped, both ways: the namespace is
    /// partitioned from those services, as by a switch that lost its uplink (nothing is
    /// refused, packets just vanish).
    pub blocked_ports: BTreeSet<u16>,
}

/// What a link counted: packets carried and dropped.
#[derive(Debug, Default)]
struct Counters {
    passed: AtomicU64,
    dropped: AtomicU64,
}

/// The state a link's threads share with the test.
struct Shared {
    impairment: Mutex<Impairment>,
    stop: AtomicBool,
    counters: Counters,
}

/// A network namespace of the test's own and the link joining it to the root namespace.
/// Dropping it stops the link and deletes the namespace.
pub(crate) struct Link {
    namespace: String,
    netns: File,
    address: Ipv4Addr,
    shared: Arc<Shared>,
    threads: Vec<JoinHandle<()>>,
}

/// Links made by this process so far: each takes the next number, for its names and address.
static LINKS: AtomicU32 = AtomicU32::new(0);

impl Link {
    /// A fresh namespace and its link, loss drawn from `seed`; `None` (said on stderr) when
    /// namespaces or TUN devices cannot be made here, unless services are required.
    pub(crate) fn create(test: &str, seed: u64) -> Option<Link> {
        needed(test, Self::try_create(seed))
    }

    fn try_create(seed: u64) -> Result<Link, String> {
        // SAFETY: geteuid(2) cannot fail and touches no memory.
        if unsafe { libc::geteuid() } != 0 {
            return Err("network namespaces and TUN devices need root".into());
        }
        // Numbers from the process id, so that two test processes at once pick apart; each
        // names one address, 198.19.0.2 to 198.19.255.251.
        let n = std::process::id() % 2000 * 32 + LINKS.fetch_add(1, Ordering::Relaxed) % 32;
        let namespace = format!("kerb-fault-{n}");
        let address = Ipv4Addr::new(198, 19, (n / 250) as u8, (n % 250 + 2) as u8);
        let (outside, inside) = (format!("kf{n}o"), format!("kf{n}i"));
        ip(&["netns", "add", &namespace])?;
        let made = Self::wire(&namespace, address, &outside, &inside);
        let (outer, inner, netns) = match made {
            Ok(made) => made,
            Err(e) => {
                let _ = ip(&["netns", "delete", &namespace]);
                return Err(e);
            }
        };
        let shared = Arc::new(Shared {
            impairment: Mutex::new(Impairment::default()),
            stop: AtomicBool::new(false),
            counters: Counters::default(),
        });
        let outer_write = outer.try_clone().map_err(|e| e.to_string())?;
        let inner_write = inner.try_clone().map_err(|e| e.to_string())?;
        let mut threads = carry(&shared, inner, outer_write, seed.wrapping_mul(2) + 1);
        threads.extend(carry(&shared, outer, inner_write, seed.wrapping_mul(2) + 2));
        Ok(Link {
            namespace,
            netns,
            address,
            shared,
            threads,
        })
    }

    /// Makes the two TUN devices, moves one into the namespace and addresses both ends:
    /// (the outer device, the inner one, the namespace's handle).
    fn wire(
        namespace: &str,
        address: Ipv4Addr,
        outside: &str,
        inside: &str,
    ) -> Result<(File, File, File), String> {
        let outer = open_tun(outside).map_err(|e| format!("/dev/net/tun ({outside}): {e}"))?;
        let inner = open_tun(inside).map_err(|e| format!("/dev/net/tun ({inside}): {e}"))?;
        let (services, here) = (SERVICES.to_string(), address.to_string());
        ip(&["link", "set", inside, "netns", namespace])?;
        ip(&["addr", "add", &services, "peer", &here, "dev", outside])?;
        ip(&["link", "set", outside, "up"])?;
        let within = |args: &[&str]| {
            let mut all = vec!["-n", namespace];
            all.extend_from_slice(args);
            ip(&all)
        };
        within(&["addr", "add", &here, "peer", &services, "dev", inside])?;
        within(&["link", "set", inside, "up"])?;
        within(&["link", "set", "lo", "up"])?;
        let netns = File::open(format!("/run/netns/{namespace}")).map_err(|e| e.to_string())?;
        Ok((outer, inner, netns))
    }

    /// The namespace's address, as the services see it.
    pub(crate) fn address(&self) -> Ipv4Addr {
        self.address
    }

    /// The namespace's name (`ip netns exec <name> …` enters it by hand).
    pub(crate) fn namespace(&self) -> &str {
        &self.namespace
    }

    /// Changes what the link does, from the next packet on.
    pub(crate) fn set(&self, impairment: Impairment) {
        *self.shared.impairment.lock().unwrap() = impairment;
    }

    /// (packets carried, packets dropped) so far, both ways together.
    pub(crate) fn counts(&self) -> (u64, u64) {
        let counters = &self.shared.counters;
        (
            counters.passed.load(Ordering::Relaxed),
            counters.dropped.load(Ordering::Relaxed),
        )
    }

    /// `command`, to be started inside the namespace.
    pub(crate) fn enter(&self, command: &mut Command) {
        let fd: RawFd = self.netns.as_raw_fd();
        // SAFETY: setns(2) is async-signal-safe and touches only the child's own state; the
        // descriptor stays open in the parent (and so in the child) while `self` lives.
        unsafe {
            command.pre_exec(move || {
                if libc::setns(fd, libc::CLONE_NEWNET) == 0 {
                    Ok(())
                } else {
                    Err(std::io::Error::last_os_error())
                }
            });
        }
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        for thread in self.threads.drain(..) {
            let _ = thread.join();
        }
        // The TUN devices go with their descriptors, closed with the threads.
        let _ = ip(&["netns", "delete", &self.namespace]);
    }
}

/// Runs `ip` with `args`; its stderr when it fails.
fn ip(args: &[&str]) -> Result<(), String> {
    let output = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("`ip` (iproute2) cannot run: {e}"))?;
    if output.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&output.stderr).trim()
        ))
    }
}

/// A TUN device named `name` (IP packets, no extra header), as a file of packets.
fn open_tun(name: &str) -> std::io::Result<File> {
    /// `struct ifreq` as TUNSETIFF reads it: the name, the flags, the rest of the union.
    #[repr(C)]
    struct InterfaceRequest {
        name: [u8; libc::IFNAMSIZ],
        flags: libc::c_short,
        _union: [u8; 22],
    }
    const TUNSETIFF: libc::c_ulong = 0x4004_54ca;
    let file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .open("/dev/net/tun")?;
    let mut request = InterfaceRequest {
        name: [0; libc::IFNAMSIZ],
        flags: (libc::IFF_TUN | libc::IFF_NO_PI) as libc::c_short,
        _union: [0; 22],
    };
    let bytes = name.as_bytes();
    if bytes.len() >= libc::IFNAMSIZ {
        return Err(std::io::Error::other("interface name too long"));
    }
    request.name[..bytes.len()].copy_from_slice(bytes);
    // SAFETY: TUNSETIFF reads and writes one `struct ifreq`, which `request` is laid out as.
    if unsafe { libc::ioctl(file.as_raw_fd(), TUNSETIFF, &mut request) } < 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(file)
}

/// One direction of a link: a thread reading packets from `from`, dropping what the
/// impairment drops, and handing the rest, each with the time it is due, to a thread that
/// writes them to `to` when they are (in order: every packet of a direction has one delay).
fn carry(shared: &Arc<Shared>, mut from: File, mut to: File, seed: u64) -> Vec<JoinHandle<()>> {
    let (due, queue) = mpsc::channel::<(Instant, Vec<u8>)>();
    let reading = {
        let shared = Arc::clone(shared);
        std::thread::spawn(move || {
            let mut random = SplitMix(seed);
            let mut buffer = vec![0u8; 65_536];
            while !shared.stop.load(Ordering::Relaxed) {
                if !readable(&from, 100) {
                    continue;
                }
                let Ok(n) = from.read(&mut buffer) else {
                    continue;
                };
                let packet = &buffer[..n];
                let delay = {
                    let impairment = shared.impairment.lock().unwrap();
                    let blocked = service_port(packet)
                        .is_some_and(|port| impairment.blocked_ports.contains(&port));
                    // Drawn for every packet, dropped or not, so the sequence of losses
                    // depends only on the seed and the packets.
                    let lost = random.chance() < impairment.loss;
                    (!blocked && !lost).then_some(impairment.delay)
                };
                let Some(delay) = delay else {
                    shared.counters.dropped.fetch_add(1, Ordering::Relaxed);
                    continue;
                };
                shared.counters.passed.fetch_add(1, Ordering::Relaxed);
                if due.send((Instant::now() + delay, packet.to_vec())).is_err() {
                    return;
                }
            }
        })
    };
    let writing = {
        let shared = Arc::clone(shared);
        std::thread::spawn(move || {
            while !shared.stop.load(Ordering::Relaxed) {
                let Ok((when, packet)) = queue.recv_timeout(Duration::from_millis(100)) else {
                    continue;
                };
                std::thread::sleep(when.saturating_duration_since(Instant::now()));
                // A packet the kernel will not take (its interface going down) is lost, as
                // on a wire.
                let _ = to.write(&packet);
            }
        })
    };
    vec![reading, writing]
}

/// Whether `file` has a packet to read within `millis`.
fn readable(file: &File, millis: i32) -> bool {
    let mut poll = libc::pollfd {
        fd: file.as_raw_fd(),
        events: libc::POLLIN,
        revents: 0,
    };
    // SAFETY: poll(2) on one valid descriptor, with a pollfd that lives across the call.
    unsafe { libc::poll(&mut poll, 1, millis) > 0 }
}

/// The port on [`SERVICES`]'s side of an IPv4 TCP or UDP packet: its destination port when
/// sent to [`SERVICES`], its source port when sent from there.
fn service_port(packet: &[u8]) -> Option<u16> {
    if packet.len() < 20 || packet[0] >> 4 != 4 || !matches!(packet[9], 6 | 17) {
        return None;
    }
    let header = usize::from(packet[0] & 0x0f) * 4;
    let ports = packet.get(header..header + 4)?;
    let (source, destination) = (
        u16::from_be_bytes([ports[0], ports[1]]),
        u16::from_be_bytes([ports[2], ports[3]]),
    );
    let services = SERVICES.octets();
    if packet[16..20] == services {
        Some(destination)
    } else if packet[12..16] == services {
        Some(source)
    } else {
        None
    }
}
