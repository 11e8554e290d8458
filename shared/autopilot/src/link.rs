//! A MAVLink link that never blocks its caller.
//!
//! A `udpout:IP:PORT` link sends from the caller's own thread: the frame is
//! written into a reused buffer and handed to a non-blocking UDP socket, so
//! the estimate reaches the wire without a hop to another thread (the hop
//! cost a wake-up: 1.5-1.7 ms at p99 on a loaded two-core machine). A
//! datagram the socket cannot take at once (its buffer full) is dropped and
//! counted, never waited for.
//!
//! Every other link (`tcpout`, `serial`, a `udpout` to a host name that needs
//! a lookup) may block in connect or write, so [`Link::send`] puts its
//! message on a bounded queue and returns; when the queue is full the oldest
//! message is dropped (and counted), because a navigation source's newest
//! estimate is the one that matters. A thread of the link's own takes
//! messages off the queue (sleeping on it: no polling) and writes them to the
//! connection. A connection that cannot be opened or a write that fails (a
//! TCP peer gone, a UDP port refused) is counted as a link error; the
//! connection is dropped and reopened no sooner than an exponential back-off
//! (100 ms doubling to 2 s) allows, and the messages that come while the link
//! is down are dropped and counted, not queued, so that the autopilot never
//! gets a burst of stale positions.

use std::io::ErrorKind;
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crossbeam_channel::{bounded, Receiver, Sender, TrySendError};
use hdrhistogram::Histogram;
use mavlink::{MavConnection, MavHeader};

use crate::dialect::MavMessage;

/// First wait before reconnecting after a failure.
const BACKOFF_MIN: Duration = Duration::from_millis(100);
/// Longest wait before reconnecting.
const BACKOFF_MAX: Duration = Duration::from_secs(2);
/// Highest latency the histograms hold, ns (a minute).
const MAX_NS: u64 = 60_000_000_000;

/// Which message it is (counted apart).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// HEARTBEAT.
    Heartbeat = 0,
    /// GPS_INPUT.
    GpsInput = 1,
    /// ODOMETRY.
    Odometry = 2,
}

impl Kind {
    /// All kinds, in index order.
    pub const ALL: [Kind; 3] = [Kind::Heartbeat, Kind::GpsInput, Kind::Odometry];

    /// The name in the report.
    pub fn name(self) -> &'static str {
        match self {
            Kind::Heartbeat => "heartbeat",
            Kind::GpsInput => "gps_input",
            Kind::Odometry => "odometry",
        }
    }
}

/// One message to send.
pub struct Outgoing {
    /// What it is.
    pub kind: Kind,
    /// The message.
    pub message: MavMessage,
    /// When the estimate it carries was published, monotonic ns (0: none,
    /// a heartbeat); its latency to the wire is recorded from there.
    pub publish_ns: u64,
}

/// What the link did.
#[derive(Clone)]
pub struct LinkStats {
    /// Messages written, by [`Kind`] index.
    pub sent: [u64; 3],
    /// Failed connects and writes.
    pub link_errors: u64,
    /// Connections opened (the first and every reconnect).
    pub connects: u64,
    /// Messages dropped: the queue full, or the link down.
    pub dropped: u64,
    /// The last link error, for the log and the report.
    pub last_error: String,
    /// From the estimate's publication to the message written to the
    /// connection, ns, by [`Kind`] index (heartbeats carry none).
    pub latency_ns: [Histogram<u64>; 3],
}

impl LinkStats {
    fn new() -> Self {
        let h = || Histogram::new_with_bounds(1, MAX_NS, 3).expect("valid histogram bounds");
        Self {
            sent: [0; 3],
            link_errors: 0,
            connects: 0,
            dropped: 0,
            last_error: String::new(),
            latency_ns: [h(), h(), h()],
        }
    }
}

/// The sending side of a MAVLink connection (see the module doc).
pub struct Link {
    path: Path,
    stats: Arc<Mutex<LinkStats>>,
    dropped: Arc<AtomicU64>,
}

/// How a [`Link`] reaches the wire.
enum Path {
    /// Straight from the caller: a non-blocking UDP socket.
    Datagram(DatagramPath),
    /// Through the link's thread.
    Queued(QueuedPath),
}

/// A `udpout` link to an IP address, sent on the caller's thread.
struct DatagramPath {
    /// Unbound until the first send; `None` again after a failed bind.
    socket: Option<UdpSocket>,
    to: SocketAddr,
    address: String,
    header: MavHeader,
    /// The frame being written, reused (no allocation per message).
    frame: Vec<u8>,
}

/// The queue to the link's thread.
struct QueuedPath {
    queue: Sender<Outgoing>,
    /// The queue's other end, to drop the oldest message when it is full.
    oldest: Receiver<Outgoing>,
}

impl Link {
    /// A link to `address` (the mavlink crate's format: `udpout:HOST:PORT`,
    /// `tcpout:HOST:PORT`, `serial:DEVICE:BAUD`) sending as
    /// `system_id`/`component_id`, holding at most `queue` messages when it
    /// sends through its thread. A connection is opened by the link's thread
    /// (a failure is a link error, retried), so this never waits on the
    /// network.
    pub fn open(address: &str, system_id: u8, component_id: u8, queue: usize) -> Link {
        let stats = Arc::new(Mutex::new(LinkStats::new()));
        let dropped = Arc::new(AtomicU64::new(0));
        let header = MavHeader {
            system_id: system_id.into(),
            component_id,
            sequence: 0,
        };
        let path = match udpout_ip(address) {
            Some(to) => Path::Datagram(DatagramPath {
                socket: None,
                to,
                address: address.to_string(),
                header,
                frame: Vec::with_capacity(MAX_FRAME),
            }),
            None => Path::Queued(QueuedPath::spawn(
                address,
                header,
                queue,
                stats.clone(),
                dropped.clone(),
            )),
        };
        Link {
            path,
            stats,
            dropped,
        }
    }

    /// Sends `message` without waiting: written to the wire now (a datagram
    /// link; dropped and counted when the socket cannot take it), or queued,
    /// dropping the oldest queued message (counted) when the queue is full.
    pub fn send(&mut self, message: Outgoing) {
        match &mut self.path {
            Path::Datagram(d) => d.send(message, &self.stats, &self.dropped),
            Path::Queued(q) => q.send(message, &self.dropped),
        }
    }

    /// A copy of the figures so far.
    pub fn stats(&self) -> LinkStats {
        let mut s = self
            .stats
            .lock()
            .map(|s| s.clone())
            .unwrap_or_else(|e| e.into_inner().clone());
        s.dropped += self.dropped.load(Ordering::Relaxed);
        s
    }

    /// The figures as the report's JSON: messages sent by kind, link errors,
    /// connects, drops, and the publish-to-wire latency (p50, p99, max, µs,
    /// and the histogram itself, hdrhistogram V2 as hex) by kind.
    pub fn stats_json(&self) -> serde_json::Value {
        let s = self.stats();
        let mut sent = serde_json::Map::new();
        let mut latency = serde_json::Map::new();
        for k in Kind::ALL {
            sent.insert(k.name().into(), s.sent[k as usize].into());
            if k != Kind::Heartbeat {
                latency.insert(k.name().into(), histogram_json(&s.latency_ns[k as usize]));
            }
        }
        serde_json::json!({
            "sent": sent,
            "link_errors": s.link_errors,
            "connects": s.connects,
            "dropped": s.dropped,
            "last_error": s.last_error,
            "send_latency": latency,
        })
    }
}

/// The longest MAVLink 2 frame: header 10, payload 255, checksum 2, signature 13.
const MAX_FRAME: usize = 280;

/// The IP address and port of a `udpout:IP:PORT` address; `None` for any
/// other address (a host name needs a lookup that may block).
fn udpout_ip(address: &str) -> Option<SocketAddr> {
    address.strip_prefix("udpout:")?.parse().ok()
}

impl DatagramPath {
    fn send(&mut self, out: Outgoing, stats: &Mutex<LinkStats>, dropped: &AtomicU64) {
        if self.socket.is_none() {
            match self.bind() {
                Ok(s) => {
                    self.socket = Some(s);
                    update(stats, |s| s.connects += 1);
                }
                Err(e) => {
                    let what = format!("cannot open a UDP socket for {}: {e}", self.address);
                    fail(stats, what);
                    dropped.fetch_add(1, Ordering::Relaxed);
                    return;
                }
            }
        }
        self.frame.clear();
        let header = self.header;
        // Per-link sequence numbers, as MAVLink asks.
        self.header.sequence = self.header.sequence.wrapping_add(1);
        if let Err(e) = mavlink::write_v2_msg(&mut self.frame, header, &out.message) {
            fail(stats, format!("cannot encode a MAVLink frame: {e}"));
            dropped.fetch_add(1, Ordering::Relaxed);
            return;
        }
        let socket = self.socket.as_ref().expect("bound above");
        match socket.send_to(&self.frame, self.to) {
            Ok(_) => {
                let wire_ns = now_ns();
                update(stats, |s| s.sent_one(&out, wire_ns));
            }
            Err(e) if e.kind() == ErrorKind::WouldBlock => {
                dropped.fetch_add(1, Ordering::Relaxed);
            }
            Err(e) => {
                fail(stats, format!("cannot send to {}: {e}", self.address));
                dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// A non-blocking socket on any local port of the destination's family.
    fn bind(&self) -> std::io::Result<UdpSocket> {
        let any: SocketAddr = if self.to.is_ipv4() {
            "0.0.0.0:0"
        } else {
            "[::]:0"
        }
        .parse()
        .expect("a valid wildcard address");
        let socket = UdpSocket::bind(any)?;
        socket.set_nonblocking(true)?;
        Ok(socket)
    }
}

impl QueuedPath {
    /// The queue and the thread that drains it into a connection to `address`.
    fn spawn(
        address: &str,
        header: MavHeader,
        queue: usize,
        stats: Arc<Mutex<LinkStats>>,
        dropped: Arc<AtomicU64>,
    ) -> QueuedPath {
        let (tx, rx) = bounded::<Outgoing>(queue.max(1));
        let thread = LinkThread {
            address: address.to_string(),
            header,
            rx: rx.clone(),
            stats,
            dropped,
        };
        std::thread::Builder::new()
            .name("mavlink-send".into())
            .spawn(move || thread.run())
            .expect("a thread for the MAVLink link");
        QueuedPath {
            queue: tx,
            oldest: rx,
        }
    }

    fn send(&self, message: Outgoing, dropped: &AtomicU64) {
        match self.queue.try_send(message) {
            Ok(()) => {}
            Err(TrySendError::Full(message)) => {
                if self.oldest.try_recv().is_ok() {
                    dropped.fetch_add(1, Ordering::Relaxed);
                }
                if self.queue.try_send(message).is_err() {
                    dropped.fetch_add(1, Ordering::Relaxed);
                }
            }
            Err(TrySendError::Disconnected(_)) => {
                dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

impl LinkStats {
    /// `out` was written to the wire at `wire_ns`.
    fn sent_one(&mut self, out: &Outgoing, wire_ns: u64) {
        self.sent[out.kind as usize] += 1;
        if out.publish_ns > 0 {
            let ns = wire_ns.saturating_sub(out.publish_ns).clamp(1, MAX_NS);
            let _ = self.latency_ns[out.kind as usize].record(ns);
        }
    }
}

/// Changes the figures under their lock.
fn update(stats: &Mutex<LinkStats>, f: impl FnOnce(&mut LinkStats)) {
    let mut s = stats.lock().unwrap_or_else(|e| e.into_inner());
    f(&mut s);
}

/// Counts a link error; says it on stderr the first time it differs from the last.
fn fail(stats: &Mutex<LinkStats>, what: String) {
    let first = {
        let mut s = stats.lock().unwrap_or_else(|e| e.into_inner());
        s.link_errors += 1;
        let first = s.last_error != what;
        s.last_error = what.clone();
        first
    };
    if first {
        eprintln!("lodestar-mavlink: {what} (counted, retrying)");
    }
}

/// `{count, p50_us, p99_us, max_us, histogram}` of a latency histogram in ns.
pub fn histogram_json(h: &Histogram<u64>) -> serde_json::Value {
    let us = |q: f64| {
        if h.is_empty() {
            0.0
        } else {
            h.value_at_quantile(q) as f64 / 1e3
        }
    };
    serde_json::json!({
        "count": h.len(),
        "p50_us": us(0.5), "p99_us": us(0.99), "max_us": h.max() as f64 / 1e3,
        "histogram": encode_hex(h),
    })
}

/// A histogram as hdrhistogram V2 bytes in hex (what the stage records use).
pub fn encode_hex(h: &Histogram<u64>) -> String {
    use hdrhistogram::serialization::{Serializer, V2Serializer};
    let mut bytes = Vec::new();
    V2Serializer::new()
        .serialize(h, &mut bytes)
        .expect("serialising into memory cannot fail");
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Reads a histogram written by [`encode_hex`].
pub fn decode_hex(hex: &str) -> Option<Histogram<u64>> {
    use hdrhistogram::serialization::Deserializer;
    if !hex.len().is_multiple_of(2) {
        return None;
    }
    let bytes: Vec<u8> = (0..hex.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(hex.get(i..i + 2)?, 16).ok())
        .collect::<Option<_>>()?;
    Deserializer::new().deserialize(&mut bytes.as_slice()).ok()
}

/// The link's thread.
struct LinkThread {
    address: String,
    header: MavHeader,
    rx: Receiver<Outgoing>,
    stats: Arc<Mutex<LinkStats>>,
    dropped: Arc<AtomicU64>,
}

type Connection = mavlink::Connection<MavMessage>;

impl LinkThread {
    fn run(self) {
        let mut connection: Option<Connection> = None;
        let mut backoff = BACKOFF_MIN;
        let mut retry_at = Instant::now();
        // Ends when the link is dropped (the queue's senders gone).
        while let Ok(out) = self.rx.recv() {
            if connection.is_none() {
                if Instant::now() < retry_at {
                    self.dropped.fetch_add(1, Ordering::Relaxed);
                    continue;
                }
                match mavlink::connect::<MavMessage>(&self.address) {
                    Ok(c) => {
                        update(&self.stats, |s| s.connects += 1);
                        connection = Some(c);
                    }
                    Err(e) => {
                        fail(
                            &self.stats,
                            format!("cannot connect to {}: {e}", self.address),
                        );
                        retry_at = Instant::now() + backoff;
                        backoff = (backoff * 2).min(BACKOFF_MAX);
                        self.dropped.fetch_add(1, Ordering::Relaxed);
                        continue;
                    }
                }
            }
            let c = connection.as_ref().expect("connected above");
            match c.send(&self.header, &out.message) {
                // No destination yet (`udpin` before the peer's first datagram).
                Ok(0) => {
                    self.dropped.fetch_add(1, Ordering::Relaxed);
                }
                Ok(_) => {
                    let wire_ns = now_ns();
                    backoff = BACKOFF_MIN;
                    update(&self.stats, |s| s.sent_one(&out, wire_ns));
                }
                Err(e) => {
                    fail(&self.stats, format!("cannot send to {}: {e}", self.address));
                    connection = None;
                    retry_at = Instant::now() + backoff;
                    backoff = (backoff * 2).min(BACKOFF_MAX);
                    self.dropped.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
    }
}

/// Monotonic time, ns (the pipeline's clock).
fn now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encode::heartbeat;
    use std::net::{TcpListener, UdpSocket};

    fn hb() -> Outgoing {
        Outgoing {
            kind: Kind::Heartbeat,
            message: MavMessage::HEARTBEAT(heartbeat()),
            publish_ns: 0,
        }
    }

    /// The queue of a link that sends through its thread.
    fn queue_of(link: &Link) -> &Receiver<Outgoing> {
        match &link.path {
            Path::Queued(q) => &q.oldest,
            Path::Datagram(_) => panic!("a datagram link has no queue"),
        }
    }

    fn wait_for(link: &Link, f: impl Fn(&LinkStats) -> bool) -> LinkStats {
        // Bounded: 5 s of 10 ms sleeps, the test's own patience.
        for _ in 0..500 {
            let s = link.stats();
            if f(&s) {
                return s;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        link.stats()
    }

    /// A UDP socket on a loopback port, waiting at most 5 s per datagram.
    fn udp_peer() -> (UdpSocket, u16) {
        let peer = UdpSocket::bind("127.0.0.1:0").unwrap();
        peer.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let port = peer.local_addr().unwrap().port();
        (peer, port)
    }

    /// The next datagram `peer` receives, parsed as one MAVLink frame.
    fn receive(peer: &UdpSocket) -> (MavHeader, MavMessage) {
        let mut buf = [0u8; 300];
        let n = peer.recv(&mut buf).unwrap();
        let mut reader = mavlink::MavlinkReader::new(&buf[..n]);
        reader.read_any_message::<MavMessage>().unwrap()
    }

    #[test]
    fn udp_messages_arrive_with_our_ids() {
        let (peer, port) = udp_peer();
        let mut link = Link::open(&format!("udpout:127.0.0.1:{port}"), 42, 197, 8);
        assert!(matches!(link.path, Path::Datagram(_)), "an IP: no thread");
        for _ in 0..3 {
            link.send(hb());
        }
        for sequence in 0..3 {
            let (header, msg) = receive(&peer);
            assert_eq!(
                (header.system_id, header.component_id, header.sequence),
                (42, 197, sequence)
            );
            assert!(matches!(msg, MavMessage::HEARTBEAT(_)));
        }
        // Sent on the caller's thread: counted before `send` returned.
        let s = link.stats();
        assert_eq!((s.sent[0], s.connects, s.link_errors), (3, 1, 0));
    }

    #[test]
    fn a_udp_link_to_a_host_name_sends_through_its_thread() {
        let (peer, port) = udp_peer();
        let mut link = Link::open(&format!("udpout:localhost:{port}"), 42, 197, 8);
        assert!(matches!(link.path, Path::Queued(_)), "a lookup may block");
        link.send(hb());
        let (header, _) = receive(&peer);
        assert_eq!((header.system_id, header.component_id), (42, 197));
        assert_eq!(wait_for(&link, |s| s.sent[0] == 1).sent[0], 1);
    }

    #[test]
    fn a_udp_link_nobody_listens_to_never_blocks() {
        // A port bound and let go: the datagrams go nowhere, as with a
        // ground station not yet started. They are sent, not refused.
        let port = UdpSocket::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let mut link = Link::open(&format!("udpout:127.0.0.1:{port}"), 1, 197, 8);
        for _ in 0..1000 {
            link.send(hb());
        }
        let s = link.stats();
        assert_eq!(s.sent[0] + s.dropped, 1000, "every message accounted for");
        assert_eq!(s.link_errors, 0, "{}", s.last_error);
    }

    #[test]
    fn a_refused_tcp_link_is_counted_and_retried_without_blocking() {
        // A port nobody listens on: bind, read the port, close.
        let port = {
            let l = TcpListener::bind("127.0.0.1:0").unwrap();
            l.local_addr().unwrap().port()
        };
        let mut link = Link::open(&format!("tcpout:127.0.0.1:{port}"), 1, 197, 4);
        for _ in 0..100 {
            link.send(hb());
        }
        let s = wait_for(&link, |s| s.link_errors >= 1 && s.dropped >= 99);
        assert!(s.link_errors >= 1, "no link error counted");
        assert_eq!(s.sent, [0, 0, 0]);
        assert!(s.dropped >= 99, "dropped {}", s.dropped);
        // A peer that comes up later gets the messages after the back-off.
        let listener = TcpListener::bind(("127.0.0.1", port)).unwrap();
        let accept = std::thread::spawn(move || listener.accept().map(|(s, _)| s));
        for _ in 0..50 {
            link.send(hb());
            std::thread::sleep(Duration::from_millis(50));
            if link.stats().sent[0] > 0 {
                break;
            }
        }
        assert!(
            link.stats().sent[0] > 0,
            "never reconnected: {}",
            link.stats().last_error
        );
        assert!(accept.join().unwrap().is_ok());
    }

    #[test]
    fn a_link_whose_thread_is_stuck_never_blocks_the_caller() {
        // `tcpin`: the link's thread takes the first message and waits in
        // accept(2) for a peer that never comes; the queue (2) fills behind it.
        let port = {
            let l = TcpListener::bind("127.0.0.1:0").unwrap();
            l.local_addr().unwrap().port()
        };
        let mut link = Link::open(&format!("tcpin:127.0.0.1:{port}"), 1, 197, 2);
        link.send(hb());
        for _ in 0..500 {
            if queue_of(&link).is_empty() {
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        assert!(queue_of(&link).is_empty(), "the link's thread took nothing");
        let (done, finished) = std::sync::mpsc::channel();
        let caller = std::thread::spawn(move || {
            for i in 2..=100 {
                let mut m = hb();
                m.publish_ns = i;
                link.send(m);
            }
            done.send(link.stats()).unwrap();
            link
        });
        // A hang detector, not a speed test: a caller that blocked would never finish.
        let s = finished
            .recv_timeout(Duration::from_secs(20))
            .expect("Link::send blocked on a stuck link");
        // 2 and 3 filled the queue; each of 4..=100 pushed the oldest out.
        assert_eq!(s.dropped, 97);
        assert_eq!(s.sent, [0, 0, 0]);
        let link = caller.join().unwrap();
        let left: Vec<u64> = queue_of(&link).try_iter().map(|m| m.publish_ns).collect();
        assert_eq!(left, vec![99, 100], "the newest two stay queued");
    }

    #[test]
    fn a_full_queue_drops_its_oldest() {
        // A link whose thread is stuck: an unbounded TCP connect is not
        // needed, the queue is filled faster than any thread drains it.
        let (tx, rx) = bounded::<Outgoing>(2);
        let mut link = Link {
            path: Path::Queued(QueuedPath {
                queue: tx,
                oldest: rx.clone(),
            }),
            stats: Arc::new(Mutex::new(LinkStats::new())),
            dropped: Arc::new(AtomicU64::new(0)),
        };
        for i in 1..=5 {
            let mut m = hb();
            m.publish_ns = i;
            link.send(m);
        }
        assert_eq!(link.stats().dropped, 3);
        let left: Vec<u64> = rx.try_iter().map(|m| m.publish_ns).collect();
        assert_eq!(left, vec![4, 5], "the newest two stay");
    }
}
