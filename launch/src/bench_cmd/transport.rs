//! One frame hop: the same bytes from one process (or thread) to another,
//! through iceoryx2 zero-copy shared memory, a Unix domain socket and an
//! in-process crossbeam channel, for 64 KiB to 8 MiB, in the same run; and
//! the bare wake-ups the OS offers between two processes (a futex in shared
//! memory, an eventfd, a Unix datagram), which carry no frame.
//!
//! Every receiver sleeps until its input arrives, as the stages do: iceoryx2
//! on the run's wake board (a futex, what the stages sleep on) and, as
//! `iceoryx2_event`, on iceoryx2's own event in a WaitSet (a Unix datagram
//! and epoll); the socket in a blocking read; crossbeam in a blocking recv,
//! whose futex wake-up between two threads of one process is the floor. The
//! sender waits 5 ms between sends so the receiver is asleep each time. The
//! hop is measured from the sender's timestamp, taken right before the send,
//! to the receiver holding the whole frame, on CLOCK_MONOTONIC; sender on
//! core 0, receivers on core 1. With the receivers asleep, all transports of
//! a size (and the three bare wake-ups) fly at once, taking turns frame by
//! frame: the VM's wake-up of an idle core moves by a third from one stretch
//! of seconds to the next, so only hops timed side by side are compared.
//! Spinning receivers are timed one transport at a time.

use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::io::{AsRawFd, FromRawFd, OwnedFd};
use std::os::unix::net::{UnixDatagram, UnixListener, UnixStream};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Duration;

use anyhow::{anyhow, bail, Context, Result};
use clap::Args;
use hdrhistogram::Histogram;
use iceoryx2::prelude::*;
use lodestar_messages::{FrameHeader, Stamp};
use lodestar_plots::{write_png, Panel, Series, Style};
use lodestar_stage::bus::Svc;
use lodestar_stage::metrics::Metrics;
use lodestar_stage::wake::WakeBoard;
use lodestar_stage::{now_ns, Bus, Topic};
use serde_json::{json, Value};

use super::pin_thread;

/// Frame sizes: 64 KiB, a 640x480 gray frame, 2 MiB, 8 MiB.
pub const SIZES: [usize; 4] = [64 * 1024, 640 * 480, 2 * 1024 * 1024, 8 * 1024 * 1024];

/// `lodestar bench transport`
#[derive(Args, Clone, Debug)]
pub struct TransportArgs {
    /// Frames per size and transport.
    #[arg(long, default_value_t = 1000)]
    pub frames: usize,
    /// Output folder.
    #[arg(long, default_value = "out/bench")]
    pub out: PathBuf,
}

/// `lodestar bench transport-peer`
#[derive(Args, Clone, Debug)]
pub struct PeerArgs {
    /// iceoryx2, iceoryx2-event, uds, futex, eventfd or datagram.
    #[arg(long)]
    pub transport: String,
    /// Frame size.
    #[arg(long)]
    pub bytes: usize,
    /// Frames to receive.
    #[arg(long)]
    pub frames: usize,
    /// iceoryx2 run name, the socket path, or for the bare wake-ups the
    /// stamp file (and, after a comma, the inherited descriptor).
    #[arg(long)]
    pub name: String,
    /// Spin instead of sleeping: the transfer cost without the wake-up.
    #[arg(long)]
    pub awake: bool,
}

const WARMUP: usize = 20;
const GAP: Duration = Duration::from_millis(5);

fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 10_000_000_000, 3).expect("bounds")
}

fn summary(h: &Histogram<u64>) -> Value {
    json!({"p50_us": h.value_at_quantile(0.5) as f64 / 1e3,
           "p99_us": h.value_at_quantile(0.99) as f64 / 1e3,
           "max_us": h.max() as f64 / 1e3, "count": h.len()})
}

/// The receiving process: records hops and prints their summary as JSON.
pub fn peer(args: &PeerArgs) -> Result<()> {
    pin_thread(1);
    let mut h = histogram();
    match args.transport.as_str() {
        "iceoryx2" | "iceoryx2-event" => {
            let bus = Bus::new(&args.name, "bench-peer", std::process::id())?;
            let frames = bus.frame_input()?;
            let wake = bus.wake_board().claim()?;
            wake.listen(Topic::Frames.wake_bit());
            let listener = bus.listener(&Topic::Frames)?;
            let waitset = WaitSetBuilder::new()
                .create::<Svc>()
                .map_err(|e| anyhow!("WaitSet: {e:?}"))?;
            let _guard = waitset
                .attach_notification(&listener)
                .map_err(|e| anyhow!("attach: {e:?}"))?;
            let event = args.transport == "iceoryx2-event";
            let mut metrics = Metrics::new("bench-peer", 0, 1);
            println!("ready");
            std::io::stdout().flush()?;
            let mut seen = 0;
            let mut last = now_ns();
            let mut since = wake.sequence();
            // The stamp to this process running again after its sleep.
            let mut woken = histogram();
            let mut woke_ns = 0;
            while seen < args.frames + WARMUP {
                if args.awake {
                    std::hint::spin_loop();
                } else if event {
                    waitset
                        .wait_and_process_once_with_timeout(
                            |_| CallbackProgression::Continue,
                            Duration::from_secs(10),
                        )
                        .map_err(|e| anyhow!("WaitSet: {e:?}"))?;
                    woke_ns = now_ns();
                    let _ = listener.try_wait(|_| {});
                } else {
                    wake.sleep(since, Duration::from_secs(10));
                    woke_ns = now_ns();
                    since = wake.sequence();
                }
                if let Some(f) = frames.latest(&mut metrics) {
                    let hop = now_ns().saturating_sub(f.user_header().stamp.publish_ns);
                    if f.payload().len() != args.bytes {
                        bail!(
                            "frame of {} bytes, expected {}",
                            f.payload().len(),
                            args.bytes
                        );
                    }
                    seen += 1;
                    last = now_ns();
                    if seen > WARMUP {
                        h.record(hop.max(1))?;
                        if !args.awake {
                            let stamp = f.user_header().stamp.publish_ns;
                            woken.record(woke_ns.saturating_sub(stamp).max(1))?;
                        }
                    }
                } else if now_ns() - last > 10_000_000_000 {
                    bail!("no frame for 10 s");
                }
            }
            if !args.awake {
                let mut v = summary(&h);
                v["woken_p50_us"] = json!(woken.value_at_quantile(0.5) as f64 / 1e3);
                println!("{v}");
                return Ok(());
            }
        }
        "futex" | "eventfd" | "datagram" => {
            let (stamp_path, fd) = match args.name.split_once(',') {
                Some((p, fd)) => (p, Some(fd.parse::<i32>().context("descriptor")?)),
                None => (args.name.as_str(), None),
            };
            let stamp = SharedStamp::open(stamp_path)?;
            // SAFETY: the descriptor was inherited from the sender for this peer alone.
            let fd = fd.map(|fd| unsafe { OwnedFd::from_raw_fd(fd) });
            let wake = match args.transport.as_str() {
                "futex" => {
                    let run = stamp_path.rsplit('/').next().unwrap_or("bench");
                    let wake = WakeBoard::open(run)?.claim()?;
                    wake.listen(1);
                    Some(wake)
                }
                _ => None,
            };
            let datagram = match (&fd, args.transport.as_str()) {
                (Some(fd), "datagram") => Some(UnixDatagram::from(fd.try_clone()?)),
                _ => None,
            };
            println!("ready");
            std::io::stdout().flush()?;
            let mut since = wake.as_ref().map_or(0, |w| w.sequence());
            for i in 0..args.frames + WARMUP {
                match (&wake, &datagram, &fd) {
                    (Some(w), _, _) => {
                        let start = now_ns();
                        while w.sequence() == since {
                            if now_ns() - start > 10_000_000_000 {
                                bail!("no wake-up for 10 s");
                            }
                            w.sleep(since, Duration::from_secs(10));
                        }
                        since = w.sequence();
                    }
                    (None, Some(d), _) => {
                        readable_within_10_s(d.as_raw_fd())?;
                        let mut b = [0u8; 8];
                        d.recv(&mut b)?;
                    }
                    (None, None, Some(fd)) => {
                        readable_within_10_s(fd.as_raw_fd())?;
                        let mut b = 0u64;
                        // SAFETY: an 8-byte read of an eventfd into a u64.
                        let n = unsafe {
                            libc::read(fd.as_raw_fd(), (&mut b as *mut u64).cast(), 8)
                        };
                        if n != 8 {
                            bail!("eventfd read: {}", std::io::Error::last_os_error());
                        }
                    }
                    _ => bail!("no wake-up to sleep on"),
                }
                let hop = now_ns().saturating_sub(stamp.get());
                if i >= WARMUP {
                    h.record(hop.max(1))?;
                }
            }
        }
        "uds" => {
            let mut stream = UnixStream::connect(&args.name)
                .with_context(|| format!("connecting to {}", args.name))?;
            println!("ready");
            std::io::stdout().flush()?;
            let mut buf = vec![0u8; 8 + args.bytes];
            stream.set_nonblocking(args.awake)?;
            for i in 0..args.frames + WARMUP {
                let mut filled = 0;
                while filled < buf.len() {
                    match stream.read(&mut buf[filled..]) {
                        Ok(0) => bail!("the sender closed the socket"),
                        Ok(n) => filled += n,
                        Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                            std::hint::spin_loop()
                        }
                        Err(e) => return Err(e.into()),
                    }
                }
                let sent = u64::from_le_bytes(buf[..8].try_into().expect("8 bytes"));
                let hop = now_ns().saturating_sub(sent);
                if i >= WARMUP {
                    h.record(hop.max(1))?;
                }
            }
        }
        other => bail!(
            "transport '{other}': expected iceoryx2, iceoryx2-event, uds, futex, eventfd or datagram"
        ),
    }
    println!("{}", summary(&h));
    Ok(())
}

/// Blocks until `fd` is readable: an error after 10 s, so that a peer whose
/// sender failed does not wait for ever.
fn readable_within_10_s(fd: i32) -> Result<()> {
    let mut p = libc::pollfd {
        fd,
        events: libc::POLLIN,
        revents: 0,
    };
    loop {
        // SAFETY: one valid pollfd.
        match unsafe { libc::poll(&mut p, 1, 10_000) } {
            1 => return Ok(()),
            0 => bail!("nothing to read for 10 s"),
            _ if std::io::Error::last_os_error().kind() == std::io::ErrorKind::Interrupted => {}
            _ => bail!("poll: {}", std::io::Error::last_os_error()),
        }
    }
}

fn start_peer(
    transport: &str,
    bytes: usize,
    frames: usize,
    name: &str,
    awake: bool,
) -> Result<std::process::Child> {
    let mut cmd = Command::new(std::env::current_exe()?);
    cmd.args(["bench", "transport-peer", "--transport", transport])
        .arg("--bytes")
        .arg(bytes.to_string())
        .arg("--frames")
        .arg(frames.to_string())
        .arg("--name")
        .arg(name)
        .stdout(Stdio::piped());
    if awake {
        cmd.arg("--awake");
    }
    let mut child = cmd.spawn()?;
    child_ready(&mut child)?;
    Ok(child)
}

fn child_ready(child: &mut std::process::Child) -> Result<()> {
    let out = child.stdout.as_mut().context("peer stdout")?;
    let mut byte = [0u8; 1];
    let mut line = Vec::new();
    while out.read(&mut byte)? == 1 && byte[0] != b'\n' {
        line.push(byte[0]);
    }
    if line != b"ready" {
        bail!("peer did not start: {}", String::from_utf8_lossy(&line));
    }
    Ok(())
}

fn finish_peer(child: std::process::Child) -> Result<Value> {
    let out = child.wait_with_output()?;
    let text = String::from_utf8_lossy(&out.stdout);
    let last = BufReader::new(text.as_bytes())
        .lines()
        .map_while(Result::ok)
        .last()
        .context("peer printed nothing")?;
    serde_json::from_str(&last).with_context(|| format!("peer output '{last}'"))
}

/// The stamp file's size: one page.
const STAMP_BYTES: usize = 4096;

/// A timestamp in a shared file page: how the bare wake-ups carry the send time.
struct SharedStamp {
    map: *mut u64,
}

impl SharedStamp {
    fn open(path: &str) -> Result<Self> {
        let map = lodestar_stage::wake::map_shared_file(
            std::path::Path::new(path),
            STAMP_BYTES,
            "the stamp file",
        )?;
        Ok(Self { map: map.cast() })
    }

    fn set(&self, ns: u64) {
        // SAFETY: the page is mapped; the atomic view keeps the store whole.
        unsafe {
            (*(self.map as *const std::sync::atomic::AtomicU64))
                .store(ns, std::sync::atomic::Ordering::SeqCst)
        }
    }

    fn get(&self) -> u64 {
        // SAFETY: as in `set`.
        unsafe {
            (*(self.map as *const std::sync::atomic::AtomicU64))
                .load(std::sync::atomic::Ordering::SeqCst)
        }
    }
}

impl Drop for SharedStamp {
    fn drop(&mut self) {
        // SAFETY: unmaps what `open` mapped.
        unsafe { libc::munmap(self.map.cast(), STAMP_BYTES) };
    }
}

/// One transport under test: the sender's end, its receiver (a peer process
/// or, for crossbeam, a thread) started and waiting, and the frames sent.
enum Hop {
    /// iceoryx2 zero-copy; the peer sleeps on the wake board or on
    /// iceoryx2's own event.
    Iceoryx2 {
        name: String,
        bytes: usize,
        // Boxed: the publisher and the node are large beside the others.
        out: Box<lodestar_stage::bus::FrameOutput>,
        bus: Box<Bus>,
        child: std::process::Child,
    },
    /// A Unix stream socket; the peer blocks in `read`.
    Socket {
        path: PathBuf,
        stream: UnixStream,
        buf: Vec<u8>,
        child: std::process::Child,
    },
    /// A bounded crossbeam channel to a thread of this process (the floor).
    Crossbeam {
        bytes: usize,
        tx: crossbeam_channel::Sender<(u64, Box<[u8]>)>,
        receiver: std::thread::JoinHandle<Value>,
    },
    /// A bare wake-up between two processes (no frame): the send time goes
    /// through a shared page, the wake-up through a futex, eventfd or datagram.
    Wake {
        name: String,
        stamp_path: String,
        stamp: SharedStamp,
        ring: Box<dyn Fn() -> Result<()>>,
        keep: Vec<OwnedFd>,
        child: std::process::Child,
    },
}

impl Hop {
    /// iceoryx2 with the peer asleep on the wake board (`iceoryx2`) or on
    /// iceoryx2's event (`iceoryx2-event`), or spinning when `awake`.
    fn iceoryx2(transport: &str, bytes: usize, frames: usize, awake: bool) -> Result<Self> {
        let name = format!("bench{}-{bytes}-{transport}", std::process::id());
        let bus = Bus::new(&name, "bench-sender", 0)?;
        let out = bus.frame_output(bytes)?;
        let child = start_peer(transport, bytes, frames, &name, awake)?;
        out.refresh();
        std::thread::sleep(Duration::from_millis(50));
        Ok(Self::Iceoryx2 {
            name,
            bytes,
            out: Box::new(out),
            bus: Box::new(bus),
            child,
        })
    }

    /// A Unix stream socket to a peer that reads whole frames.
    fn socket(bytes: usize, frames: usize, awake: bool) -> Result<Self> {
        let path = std::env::temp_dir().join(format!(
            "lodestar-bench-{}-{bytes}.sock",
            std::process::id()
        ));
        let _ = std::fs::remove_file(&path);
        let listener = UnixListener::bind(&path)?;
        let child = start_peer(
            "uds",
            bytes,
            frames,
            path.to_str().context("socket path")?,
            awake,
        )?;
        let (stream, _) = listener.accept()?;
        Ok(Self::Socket {
            path,
            stream,
            buf: vec![7u8; 8 + bytes],
            child,
        })
    }

    /// A crossbeam channel to a receiver thread on core 1.
    fn crossbeam(bytes: usize, frames: usize, awake: bool) -> Self {
        let (tx, rx) = crossbeam_channel::bounded::<(u64, Box<[u8]>)>(1);
        let receiver = std::thread::spawn(move || {
            pin_thread(1);
            let mut h = histogram();
            for i in 0..frames + WARMUP {
                let received = if awake {
                    loop {
                        match rx.try_recv() {
                            Ok(v) => break Ok(v),
                            Err(crossbeam_channel::TryRecvError::Empty) => std::hint::spin_loop(),
                            Err(e) => break Err(e),
                        }
                    }
                } else {
                    rx.recv()
                        .map_err(|_| crossbeam_channel::TryRecvError::Disconnected)
                };
                let Ok((sent, frame)) = received else { break };
                let hop = now_ns().saturating_sub(sent);
                assert_eq!(frame.len(), bytes);
                if i >= WARMUP {
                    let _ = h.record(hop.max(1));
                }
            }
            summary(&h)
        });
        Self::Crossbeam {
            bytes,
            tx,
            receiver,
        }
    }

    /// A bare wake-up between two processes, without a frame: `futex` (a
    /// slot of a wake board, as the stages use), `eventfd` or `datagram` (a
    /// Unix datagram socket pair, iceoryx2's event underneath).
    fn os_wake(transport: &str, frames: usize) -> Result<Self> {
        let name = format!("lodestar-bench-wake-{}-{transport}", std::process::id());
        let stamp_path = format!("/dev/shm/{name}");
        let stamp = SharedStamp::open(&stamp_path)?;
        let mut keep: Vec<OwnedFd> = Vec::new();
        let (peer_name, ring): (String, Box<dyn Fn() -> Result<()>>) = match transport {
            "futex" => {
                WakeBoard::remove(&name);
                let board = WakeBoard::open(&name)?;
                (
                    stamp_path.clone(),
                    Box::new(move || {
                        board.ring(1);
                        Ok(())
                    }),
                )
            }
            "eventfd" => {
                // SAFETY: a new eventfd, inherited by the peer (no CLOEXEC).
                let fd = unsafe { libc::eventfd(0, 0) };
                if fd < 0 {
                    bail!("eventfd: {}", std::io::Error::last_os_error());
                }
                // SAFETY: just created, owned here.
                let fd = unsafe { OwnedFd::from_raw_fd(fd) };
                let raw = fd.as_raw_fd();
                keep.push(fd);
                (
                    format!("{stamp_path},{raw}"),
                    Box::new(move || {
                        let one = 1u64;
                        // SAFETY: an 8-byte write to an eventfd.
                        if unsafe { libc::write(raw, (&one as *const u64).cast(), 8) } != 8 {
                            bail!("eventfd write: {}", std::io::Error::last_os_error());
                        }
                        Ok(())
                    }),
                )
            }
            "datagram" => {
                let (mine, theirs) = UnixDatagram::pair()?;
                let theirs = OwnedFd::from(theirs);
                // The peer inherits its end: clear close-on-exec.
                // SAFETY: fcntl on a descriptor owned here.
                unsafe { libc::fcntl(theirs.as_raw_fd(), libc::F_SETFD, 0) };
                let raw = theirs.as_raw_fd();
                keep.push(theirs);
                (
                    format!("{stamp_path},{raw}"),
                    Box::new(move || {
                        mine.send(&[1u8; 8])?;
                        Ok(())
                    }),
                )
            }
            other => bail!("no bare wake-up '{other}'"),
        };
        let child = start_peer(transport, 8, frames, &peer_name, false)?;
        std::thread::sleep(Duration::from_millis(50));
        Ok(Self::Wake {
            name,
            stamp_path,
            stamp,
            ring,
            keep,
            child,
        })
    }

    /// Sends one frame (or, for a bare wake-up, one ring), stamped right
    /// before the send.
    fn send(&mut self) -> Result<()> {
        match self {
            Self::Iceoryx2 { out, bytes, .. } => {
                let mut sample = out.loan(*bytes)?;
                *sample.user_header_mut() = FrameHeader {
                    stamp: Stamp::new(0, 0, now_ns()),
                    width: *bytes as u32,
                    height: 1,
                    intrinsics: [1.0, 1.0, 0.0, 0.0],
                };
                out.send(sample)
            }
            Self::Socket { stream, buf, .. } => {
                buf[..8].copy_from_slice(&now_ns().to_le_bytes());
                Ok(stream.write_all(buf)?)
            }
            Self::Crossbeam { tx, bytes, .. } => {
                let frame = vec![7u8; *bytes].into_boxed_slice();
                tx.send((now_ns(), frame))
                    .map_err(|_| anyhow!("the crossbeam receiver is gone"))
            }
            Self::Wake { stamp, ring, .. } => {
                stamp.set(now_ns());
                ring()
            }
        }
    }

    /// Whether the receiver has all it waits for after `sent` sends. An
    /// iceoryx2 frame sent before the peer's subscriber was connected is not
    /// delivered, so there the peer's exit tells.
    fn done(&mut self, sent: usize, frames: usize) -> Result<bool> {
        Ok(match self {
            Self::Iceoryx2 { child, .. } => {
                child.try_wait()?.is_some() || sent >= 3 * (frames + WARMUP)
            }
            _ => sent >= frames + WARMUP,
        })
    }

    /// The receiver's summary of its hops; removes what the case made.
    fn finish(self) -> Result<Value> {
        match self {
            Self::Iceoryx2 {
                name,
                out,
                bus,
                child,
                ..
            } => {
                let result = finish_peer(child);
                drop(out);
                drop(bus);
                WakeBoard::remove(&name);
                result
            }
            Self::Socket {
                path,
                stream,
                child,
                ..
            } => {
                let result = finish_peer(child);
                drop(stream);
                let _ = std::fs::remove_file(&path);
                result
            }
            Self::Crossbeam { tx, receiver, .. } => {
                drop(tx);
                receiver
                    .join()
                    .map_err(|_| anyhow!("the crossbeam receiver panicked"))
            }
            Self::Wake {
                name,
                stamp_path,
                stamp,
                keep,
                child,
                ..
            } => {
                let result = finish_peer(child);
                drop(keep);
                drop(stamp);
                let _ = std::fs::remove_file(&stamp_path);
                WakeBoard::remove(&name);
                result
            }
        }
    }
}

/// Flies `hops` in turn, one send every [`GAP`]: each receiver is asleep
/// when its frame comes (it waits `GAP` times the number of hops between
/// two), and a slow stretch of the VM falls on every transport alike, so
/// their ratios are taken under the same conditions.
fn interleaved(mut hops: Vec<Hop>, frames: usize) -> Result<Vec<Value>> {
    let mut sent = vec![0usize; hops.len()];
    let mut finished = vec![false; hops.len()];
    while finished.iter().any(|f| !f) {
        for (i, hop) in hops.iter_mut().enumerate() {
            if finished[i] {
                continue;
            }
            if hop.done(sent[i], frames)? {
                finished[i] = true;
                continue;
            }
            hop.send()?;
            sent[i] += 1;
            std::thread::sleep(GAP);
        }
    }
    hops.into_iter().map(Hop::finish).collect()
}

/// One size, receivers asleep, in one interleaved flight: iceoryx2 on the
/// wake board, the socket, crossbeam and iceoryx2 on its own event.
fn measure_asleep(bytes: usize, frames: usize) -> Result<[Value; 4]> {
    let hops = vec![
        Hop::iceoryx2("iceoryx2", bytes, frames, false)?,
        Hop::socket(bytes, frames, false)?,
        Hop::crossbeam(bytes, frames, false),
        Hop::iceoryx2("iceoryx2-event", bytes, frames, false)?,
    ];
    interleaved(hops, frames)?
        .try_into()
        .map_err(|_| anyhow!("four hops give four summaries"))
}

/// One size, receivers spinning: one transport at a time (two spinning
/// receivers on one core would time each other's slices), no event case.
fn measure_awake(bytes: usize, frames: usize) -> Result<[Value; 4]> {
    let one = |hop: Hop| interleaved(vec![hop], frames).map(|mut v| v.remove(0));
    Ok([
        one(Hop::iceoryx2("iceoryx2", bytes, frames, true)?)?,
        one(Hop::socket(bytes, frames, true)?)?,
        one(Hop::crossbeam(bytes, frames, true))?,
        Value::Null,
    ])
}

/// Runs the benchmark and writes `transport.json` and `transport.png`.
///
/// The contract's fields are the hop to a sleeping receiver, as in the
/// pipeline; the `*_awake_*` fields repeat it with a spinning receiver, which
/// leaves the transfer alone without the wake-up.
pub fn run(args: &TransportArgs) -> Result<()> {
    pin_thread(0);
    let mut cases = Vec::new();
    let f = |v: &Value, k: &str| v[k].as_f64().unwrap_or(f64::NAN);
    println!("bare wake-ups between two processes (no frame), receiver asleep:");
    let mut os_wake = serde_json::Map::new();
    let wakes = ["futex", "eventfd", "datagram"];
    let hops = wakes
        .iter()
        .map(|t| Hop::os_wake(t, args.frames))
        .collect::<Result<Vec<_>>>()?;
    for (&transport, v) in wakes.iter().zip(interleaved(hops, args.frames)?) {
        println!(
            "{transport:>9} | p50 {:>7.1} us  p99 {:>7.1} us",
            f(&v, "p50_us"),
            f(&v, "p99_us")
        );
        os_wake.insert(transport.into(), v);
    }
    for awake in [false, true] {
        println!(
            "receiver {}:",
            if awake {
                "awake (spinning: the transfer alone)"
            } else {
                "asleep until the frame arrives (as in the pipeline)"
            }
        );
        println!(
            "{:>9} | {:>10} {:>10} | {:>10} {:>10} | {:>10} {:>10} | {:>10} {:>10} | {:>9} {:>10}",
            "bytes",
            "iox2 p50",
            "iox2 p99",
            "event p50",
            "event p99",
            "uds p50",
            "uds p99",
            "xbeam p50",
            "xbeam p99",
            "uds/iox2",
            "iox2/floor"
        );
        for (i, &bytes) in SIZES.iter().enumerate() {
            let [iox, uds, xb, event] = if awake {
                measure_awake(bytes, args.frames)?
            } else {
                measure_asleep(bytes, args.frames)?
            };
            let ratio = f(&uds, "p50_us") / f(&iox, "p50_us");
            let over_floor = f(&iox, "p50_us") / f(&xb, "p50_us");
            println!(
                "{:>9} | {:>10.1} {:>10.1} | {:>10.1} {:>10.1} | {:>10.1} {:>10.1} | {:>10.1} {:>10.1} | {:>8.1}x {:>9.2}x",
                bytes,
                f(&iox, "p50_us"),
                f(&iox, "p99_us"),
                f(&event, "p50_us"),
                f(&event, "p99_us"),
                f(&uds, "p50_us"),
                f(&uds, "p99_us"),
                f(&xb, "p50_us"),
                f(&xb, "p99_us"),
                ratio,
                over_floor
            );
            let suffix = if awake { "_awake" } else { "" };
            if !awake {
                cases.push(json!({"bytes": bytes, "frames": args.frames}));
            }
            let c = cases[i].as_object_mut().expect("object");
            let mut named = vec![("iceoryx2", &iox), ("uds", &uds), ("crossbeam", &xb)];
            if !awake {
                named.push(("iceoryx2_event", &event));
            }
            for (name, v) in named {
                for q in ["p50", "p99", "max"] {
                    c.insert(
                        format!("{name}{suffix}_{q}_us"),
                        json!(f(v, &format!("{q}_us"))),
                    );
                }
            }
            c.insert(format!("uds_over_iceoryx2{suffix}_p50"), json!(ratio));
            c.insert(
                format!("uds_over_iceoryx2{suffix}_p99"),
                json!(f(&uds, "p99_us") / f(&iox, "p99_us")),
            );
            if !awake {
                for (name, v) in [("iceoryx2", &iox), ("iceoryx2_event", &event)] {
                    c.insert(format!("{name}_woken_p50_us"), json!(f(v, "woken_p50_us")));
                }
                c.insert("iceoryx2_over_floor_p50".into(), json!(over_floor));
                c.insert(
                    "iceoryx2_event_over_floor_p50".into(),
                    json!(f(&event, "p50_us") / f(&xb, "p50_us")),
                );
            }
        }
    }
    std::fs::create_dir_all(&args.out)?;
    let report = json!({"cases": cases, "os_wake": os_wake,
        "method": "one-way hop, sender core 0, receiver core 1, 5 ms between sends, CLOCK_MONOTONIC; asleep: all transports of a size interleaved frame by frame (likewise the os_wake cases); plain fields: receiver asleep until the frame arrives (iceoryx2: the run's wake board, a futex in shared memory, as the stages sleep; iceoryx2_event: iceoryx2's event in a WaitSet; uds: blocking read; crossbeam: blocking recv between two threads, the floor); *_over_floor_p50: p50 over crossbeam's; *_woken_p50_us: the stamp to the iceoryx2 peer running again after its sleep, before it takes the sample; *_awake_*: receiver spinning; os_wake: bare wake-ups between two processes without a frame"});
    let path = args.out.join("transport.json");
    std::fs::write(&path, serde_json::to_string_pretty(&report)?)?;
    let series = |key: &str, label: &str, color| Series {
        label: label.into(),
        points: report["cases"]
            .as_array()
            .expect("cases")
            .iter()
            .map(|c| {
                (
                    (c["bytes"].as_f64().unwrap() / 1024.0).log2(),
                    c[key].as_f64().unwrap(),
                )
            })
            .collect(),
        color,
        style: Style::Line,
    };
    let panel = |mode: &str, q: &str| Panel {
        title: format!(
            "one frame hop, {q}, receiver {} (x: log2 KiB: 6 = 64 KiB, 13 = 8 MiB)",
            if mode.is_empty() { "asleep" } else { "awake" }
        ),
        x_label: "log2(frame size / KiB)".into(),
        y_label: "us".into(),
        series: vec![
            series(
                &format!("iceoryx2{mode}_{q}_us"),
                "iceoryx2 zero-copy",
                (40, 90, 200),
            ),
            series(&format!("uds{mode}_{q}_us"), "Unix socket", (210, 40, 40)),
            series(
                &format!("crossbeam{mode}_{q}_us"),
                "crossbeam (in-process)",
                (40, 150, 60),
            ),
        ]
        .into_iter()
        .chain(mode.is_empty().then(|| {
            series(
                &format!("iceoryx2_event_{q}_us"),
                "iceoryx2 on its own event",
                (140, 140, 140),
            )
        }))
        .collect(),
        bands: Vec::new(),
    };
    write_png(
        &args.out.join("transport.png"),
        &[panel("", "p50"), panel("", "p99"), panel("_awake", "p50")],
        1000,
        340,
    )?;
    println!("wrote {} and transport.png", path.display());
    Ok(())
}
