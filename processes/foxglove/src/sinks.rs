//! The bridge's worker thread: it owns the Foxglove context, the WebSocket
//! server and the MCAP writer, converts what the bus loop hands it and logs
//! it to every sink (the SDK sends each message to each sink subscribed to
//! its channel). The bus loop only copies what it needs out of shared memory
//! and offers it on a bounded queue; when the queue is full the item is
//! dropped and counted, so encoding, compression and slow clients never
//! stall the loop, and the loop never stalls a stage.
//!
//! The MCAP file is flushed (its chunk finished) every [`FLUSH_NS`]: what it
//! holds then is on disk even if the process is killed, and [`Progress`]
//! says up to which tick.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use anyhow::{anyhow, Context as _, Result};
use foxglove::messages::{Color, ImageAnnotations, LocationFix, PoseInFrame, RawImage, Timestamp};
use foxglove::{Channel, Context, McapCompression, McapWriteOptions, McapWriter, RawChannel};
use foxglove::{McapWriterHandle, Schema, WebSocketServer, WebSocketServerHandle};
use lodestar_messages::{CorrespondenceMsg, EstimateMsg, Fix, FixStatus, StageStats, Truth};
use lodestar_world::geo::GeoFrame;
use serde::Serialize;

use crate::convert::{self, UnixClock};

/// Items the queue holds; beyond it the bus loop drops and counts.
const QUEUE: usize = 1024;
/// Images in the queue at most (each is a whole frame).
const IMAGES_IN_FLIGHT: usize = 2;
/// MCAP flush period, ns: at most this much of a killed bridge's recording is lost.
const FLUSH_NS: u64 = 1_000_000_000;
/// MCAP chunk size, bytes (zstd compresses each chunk).
const CHUNK_BYTES: u64 = 1 << 20;
/// How long a successor retries binding the server's port while its
/// predecessor lets go of it, ms.
const BIND_RETRY_MS: u64 = 5_000;

/// Where the bridge sends things, from its config.
#[derive(Clone, Debug)]
pub struct SinkSettings {
    /// WebSocket server address, `HOST:PORT`.
    pub address: Option<String>,
    /// This instance's MCAP segment.
    pub record: Option<PathBuf>,
    /// The world folder (its `world.json` has the CRS).
    pub world: PathBuf,
    /// Reprojection threshold of a frame-to-map inlier, px.
    pub inlier_px: f64,
    /// Retry the bind while a predecessor still holds the port.
    pub retry_bind: bool,
}

/// One thing for the worker, copied out of shared memory.
pub enum Item {
    /// A camera frame, gray, row-major.
    Image {
        /// Capture time, monotonic ns.
        capture_ns: u64,
        /// Width, px.
        width: u32,
        /// Height, px.
        height: u32,
        /// The pixels.
        pixels: Vec<u8>,
    },
    /// A filter estimate.
    Estimate(Box<EstimateMsg>),
    /// A fix with the frame's correspondences and the camera's intrinsics.
    Fix(Box<Fix>, Vec<CorrespondenceMsg>, [f64; 4]),
    /// The true state and the reference.
    Truth(Truth),
    /// The estimate's error against the truth at one tick (a JSON message), at its capture time.
    Accuracy(u64, serde_json::Value),
    /// The latest stats of every stage process.
    Stats(u64, Vec<StageStats>),
}

impl Item {
    /// The channel group an item counts under when dropped.
    fn kind(&self) -> &'static str {
        match self {
            Item::Image { .. } => "image",
            Item::Estimate(_) => "estimate",
            Item::Fix(..) => "fix",
            Item::Truth(_) => "truth",
            Item::Accuracy(..) => "accuracy",
            Item::Stats(..) => "stats",
        }
    }
}

/// What the recording holds so far, for the stage's record (and so the
/// report): updated by the worker after each flush.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Progress {
    /// The MCAP segment this instance writes.
    pub path: Option<PathBuf>,
    /// Ticks of the first and last estimate on disk.
    pub first_tick: Option<u64>,
    /// See `first_tick`.
    pub last_tick: Option<u64>,
    /// Messages on disk per topic.
    pub messages: BTreeMap<String, u64>,
    /// The file was closed cleanly (its summary and footer are written).
    pub complete: bool,
    /// The WebSocket server's port, once it listens.
    pub port: Option<u16>,
    /// Items the bus loop dropped because the worker was behind, per kind.
    pub dropped: BTreeMap<String, u64>,
    /// Why the worker stopped, if it failed.
    pub error: Option<String>,
}

/// The bus loop's end of the worker.
pub struct Outlet {
    tx: Option<SyncSender<Item>>,
    images: Arc<AtomicUsize>,
    progress: Arc<Mutex<Progress>>,
    worker: Option<JoinHandle<()>>,
}

impl Outlet {
    /// Starts the worker. With `wait`, returns only once the sinks are set
    /// up (and fails if they cannot be); otherwise the worker sets them up
    /// on its own and a failure shows in [`Outlet::failure`].
    pub fn start(settings: SinkSettings, wait: bool) -> Result<Self> {
        let (tx, rx) = sync_channel(QUEUE);
        let images = Arc::new(AtomicUsize::new(0));
        let progress = Arc::new(Mutex::new(Progress {
            path: settings.record.clone(),
            ..Default::default()
        }));
        let (ready_tx, ready_rx) = sync_channel::<Result<(), String>>(1);
        let worker = {
            let images = images.clone();
            let progress = progress.clone();
            std::thread::Builder::new()
                .name("foxglove-sinks".into())
                .spawn(move || {
                    let sinks = Sinks::open(&settings);
                    let ok = sinks.as_ref().map(|_| ()).map_err(|e| format!("{e:#}"));
                    let _ = ready_tx.send(ok.clone());
                    match sinks {
                        Ok(mut s) => {
                            progress.lock().expect("progress").port = s.port;
                            s.run(rx, &images, &progress);
                        }
                        Err(e) => progress.lock().expect("progress").error = Some(format!("{e:#}")),
                    }
                })
                .context("cannot start the bridge's worker thread")?
        };
        if wait {
            ready_rx
                .recv()
                .map_err(|_| anyhow!("the bridge's worker thread died while starting"))?
                .map_err(|e| anyhow!(e))?;
        }
        Ok(Self {
            tx: Some(tx),
            images,
            progress,
            worker: Some(worker),
        })
    }

    /// Offers `item` to the worker; when it is behind, the item is dropped
    /// and counted. Returns true when queued.
    pub fn offer(&self, item: Item) -> bool {
        let Some(tx) = &self.tx else { return false };
        let image = matches!(item, Item::Image { .. });
        if image && self.images.load(Ordering::Acquire) >= IMAGES_IN_FLIGHT {
            self.count_drop("image");
            return false;
        }
        let kind = item.kind();
        if image {
            self.images.fetch_add(1, Ordering::AcqRel);
        }
        match tx.try_send(item) {
            Ok(()) => true,
            Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                if image {
                    self.images.fetch_sub(1, Ordering::AcqRel);
                }
                self.count_drop(kind);
                false
            }
        }
    }

    fn count_drop(&self, kind: &str) {
        let mut p = self.progress.lock().expect("progress");
        *p.dropped.entry(kind.into()).or_insert(0) += 1;
    }

    /// The recording's progress.
    pub fn progress(&self) -> Progress {
        self.progress.lock().expect("progress").clone()
    }

    /// The worker's error, if it stopped on one.
    pub fn failure(&self) -> Option<String> {
        self.progress.lock().expect("progress").error.clone()
    }

    /// Lets the worker log what is queued, close the MCAP file and stop.
    pub fn close(&mut self) {
        self.tx = None;
        if let Some(w) = self.worker.take() {
            let _ = w.join();
        }
    }
}

impl Drop for Outlet {
    fn drop(&mut self) {
        self.close();
    }
}

/// The channels of the bridge, by topic.
/// When a message happened: its timestamp, its log time (Unix ns) and tick.
struct MessageTime {
    ts: Timestamp,
    unix: u64,
    tick: u64,
}

struct Channels {
    image: Channel<RawImage>,
    inliers: Channel<ImageAnnotations>,
    estimate_pose: Channel<PoseInFrame>,
    estimate_location: Channel<LocationFix>,
    fix_pose: Channel<PoseInFrame>,
    fix_location: Channel<LocationFix>,
    truth_pose: Channel<PoseInFrame>,
    truth_location: Channel<LocationFix>,
    reference_location: Channel<LocationFix>,
    accuracy: Arc<RawChannel>,
    stats: Arc<RawChannel>,
}

/// The topics, as the layout in docs/ and the tests name them.
pub mod topics {
    /// Camera frames (`foxglove.RawImage`, mono8).
    pub const IMAGE: &str = "/camera/image";
    /// Frame-to-map correspondences, inliers of the fix green (`foxglove.ImageAnnotations`).
    pub const INLIERS: &str = "/camera/inliers";
    /// The filter's estimate (`foxglove.PoseInFrame`).
    pub const ESTIMATE_POSE: &str = "/estimate/pose";
    /// The filter's estimate with its covariance (`foxglove.LocationFix`).
    pub const ESTIMATE_LOCATION: &str = "/estimate/location";
    /// Each fix's camera pose (`foxglove.PoseInFrame`).
    pub const FIX_POSE: &str = "/fix/pose";
    /// Each fix's camera centre with its covariance (`foxglove.LocationFix`).
    pub const FIX_LOCATION: &str = "/fix/location";
    /// The true position (`foxglove.PoseInFrame`).
    pub const TRUTH_POSE: &str = "/truth/pose";
    /// The true position (`foxglove.LocationFix`).
    pub const TRUTH_LOCATION: &str = "/truth/location";
    /// The reference trajectory (`foxglove.LocationFix`).
    pub const REFERENCE_LOCATION: &str = "/reference/location";
    /// Error against the truth and sigma per tick (JSON).
    pub const ACCURACY: &str = "/accuracy";
    /// Per-stage latency and deadline counters (JSON).
    pub const STATS: &str = "/stats";
}

fn json_channel(
    ctx: &Arc<Context>,
    topic: &str,
    name: &str,
    schema: &str,
) -> Result<Arc<RawChannel>> {
    ctx.channel_builder(topic)
        .message_encoding("json")
        .schema(Schema::new(name, "jsonschema", schema.as_bytes().to_vec()))
        .build_raw()
        .map_err(|e| anyhow!("cannot open the channel {topic}: {e}"))
}

impl Channels {
    fn new(ctx: &Arc<Context>) -> Result<Self> {
        use topics::*;
        Ok(Self {
            image: ctx.channel_builder(IMAGE).build(),
            inliers: ctx.channel_builder(INLIERS).build(),
            estimate_pose: ctx.channel_builder(ESTIMATE_POSE).build(),
            estimate_location: ctx.channel_builder(ESTIMATE_LOCATION).build(),
            fix_pose: ctx.channel_builder(FIX_POSE).build(),
            fix_location: ctx.channel_builder(FIX_LOCATION).build(),
            truth_pose: ctx.channel_builder(TRUTH_POSE).build(),
            truth_location: ctx.channel_builder(TRUTH_LOCATION).build(),
            reference_location: ctx.channel_builder(REFERENCE_LOCATION).build(),
            accuracy: json_channel(ctx, ACCURACY, "lodestar.Accuracy", convert::ACCURACY_SCHEMA)?,
            stats: json_channel(ctx, STATS, "lodestar.StageLatency", convert::LATENCY_SCHEMA)?,
        })
    }
}

/// The worker's sinks and channels.
struct Sinks {
    _ctx: Arc<Context>,
    server: Option<WebSocketServerHandle>,
    port: Option<u16>,
    mcap: Option<McapWriterHandle<BufWriter<File>>>,
    channels: Channels,
    geo: GeoFrame,
    clock: UnixClock,
    inlier_px: f64,
    /// Messages logged per topic since the start, and the estimate ticks.
    logged: BTreeMap<String, u64>,
    first_tick: Option<u64>,
    last_tick: Option<u64>,
}

fn parse_address(address: &str) -> Result<(String, u16)> {
    let addr: std::net::SocketAddr = address
        .parse()
        .map_err(|e| anyhow!("foxglove.address '{address}': expected HOST:PORT ({e})"))?;
    Ok((addr.ip().to_string(), addr.port()))
}

impl Sinks {
    fn open(s: &SinkSettings) -> Result<Self> {
        let geo = lodestar_world::World::geo_frame_of(&s.world)?;
        let ctx = Context::new();
        let channels = Channels::new(&ctx)?;
        let mcap = match &s.record {
            Some(path) => {
                if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
                    std::fs::create_dir_all(dir)
                        .with_context(|| format!("cannot create {}", dir.display()))?;
                }
                let file = File::create(path)
                    .with_context(|| format!("cannot create the recording {}", path.display()))?;
                let options = McapWriteOptions::new()
                    .compression(Some(McapCompression::Zstd))
                    .chunk_size(Some(CHUNK_BYTES));
                Some(
                    McapWriter::with_options(options)
                        .context(&ctx)
                        .create(BufWriter::new(file))
                        .map_err(|e| anyhow!("cannot write {}: {e}", path.display()))?,
                )
            }
            None => None,
        };
        let (server, port) = match &s.address {
            Some(address) => {
                let (host, port) = parse_address(address)?;
                let deadline = lodestar_stage::now_ns() + BIND_RETRY_MS * 1_000_000;
                let handle = loop {
                    match WebSocketServer::new()
                        .name("lodestar")
                        .bind(host.clone(), port)
                        .context(&ctx)
                        .start_blocking()
                    {
                        Ok(h) => break h,
                        // The predecessor still holds the port: it lets go as it leaves.
                        Err(_) if s.retry_bind && lodestar_stage::now_ns() < deadline => {
                            std::thread::sleep(Duration::from_millis(50));
                        }
                        Err(e) => {
                            return Err(anyhow!(
                                "cannot serve Foxglove on {address} (foxglove.address): {e}"
                            ))
                        }
                    }
                };
                let port = handle.port();
                eprintln!(
                    "lodestar-foxglove: serving ws://{host}:{port} (subprotocol foxglove.sdk.v1)"
                );
                (Some(handle), Some(port))
            }
            None => (None, None),
        };
        Ok(Self {
            _ctx: ctx,
            server,
            port,
            mcap,
            channels,
            geo,
            clock: UnixClock::now(),
            inlier_px: s.inlier_px,
            logged: BTreeMap::new(),
            first_tick: None,
            last_tick: None,
        })
    }

    fn count(&mut self, topic: &str) {
        *self.logged.entry(topic.to_string()).or_insert(0) += 1;
    }

    fn wgs84(&self, p: &[f64]) -> Option<(f64, f64, f64)> {
        self.geo.to_wgs84(p[0], p[1], p[2]).ok()
    }

    /// The message times of a capture at `capture_ns` of `tick`.
    fn at(&self, capture_ns: u64, tick: u64) -> MessageTime {
        MessageTime {
            ts: self.clock.timestamp(capture_ns),
            unix: self.clock.unix_ns(capture_ns),
            tick,
        }
    }

    /// Logs the local point `frame.1` as a `LocationFix` of `frame.0` on the
    /// channel `channel` picks (named `topic`), when the world's CRS maps it
    /// to WGS 84.
    fn log_location(
        &mut self,
        channel: fn(&Channels) -> &Channel<LocationFix>,
        topic: &'static str,
        at: &MessageTime,
        frame: (&str, &[f64]),
        covariance: Option<[[f64; 3]; 3]>,
        colour: Color,
    ) {
        let Some(lla) = self.wgs84(frame.1) else {
            return;
        };
        let fix = convert::location(at.ts, at.tick, frame.0, lla, covariance, Some(colour));
        channel(&self.channels).log_with_time(&fix, at.unix);
        self.count(topic);
    }

    fn log(&mut self, item: Item, images: &AtomicUsize) {
        use topics::*;
        match item {
            Item::Image {
                capture_ns,
                width,
                height,
                pixels,
            } => {
                images.fetch_sub(1, Ordering::AcqRel);
                let ts = self.clock.timestamp(capture_ns);
                let msg = convert::image(ts, width, height, pixels);
                self.channels
                    .image
                    .log_with_time(&msg, self.clock.unix_ns(capture_ns));
                self.count(IMAGE);
            }
            Item::Estimate(e) => {
                let at = self.at(e.stamp.capture_ns, e.stamp.tick);
                let position = [e.x[0], e.x[1], e.x[2]];
                let pose = convert::pose(at.ts, position, nalgebra::UnitQuaternion::identity());
                self.channels.estimate_pose.log_with_time(&pose, at.unix);
                self.count(ESTIMATE_POSE);
                let cov = std::array::from_fn(|i| std::array::from_fn(|j| e.p[i][j]));
                self.log_location(
                    |c| &c.estimate_location,
                    ESTIMATE_LOCATION,
                    &at,
                    (WORLD_FRAME_ESTIMATE, &position),
                    Some(cov),
                    convert::rgb(0.2, 0.5, 1.0),
                );
                self.first_tick.get_or_insert(e.stamp.tick);
                self.last_tick = Some(e.stamp.tick);
            }
            Item::Fix(f, matches, intrinsics) => {
                if f.status() != Some(FixStatus::Ok) {
                    return;
                }
                let at = self.at(f.stamp.capture_ns, f.stamp.tick);
                let pose = convert::pose(at.ts, f.centre, convert::camera_orientation(&f.rotation));
                self.channels.fix_pose.log_with_time(&pose, at.unix);
                self.count(FIX_POSE);
                self.log_location(
                    |c| &c.fix_location,
                    FIX_LOCATION,
                    &at,
                    ("fix", &f.centre),
                    Some(f.centre_covariance),
                    convert::rgb(1.0, 0.6, 0.1),
                );
                if !matches.is_empty() {
                    let (inl, out) = convert::split_inliers(
                        &matches,
                        &f.rotation,
                        &f.centre,
                        &intrinsics,
                        self.inlier_px,
                    );
                    let a = convert::annotations(at.ts, &inl, &out);
                    self.channels.inliers.log_with_time(&a, at.unix);
                    self.count(INLIERS);
                }
            }
            Item::Truth(t) => {
                let at = self.at(t.stamp.capture_ns, t.stamp.tick);
                let position = [t.state[0], t.state[1], t.state[2]];
                let pose = convert::pose(at.ts, position, nalgebra::UnitQuaternion::identity());
                self.channels.truth_pose.log_with_time(&pose, at.unix);
                self.count(TRUTH_POSE);
                self.log_location(
                    |c| &c.truth_location,
                    TRUTH_LOCATION,
                    &at,
                    ("truth", &position),
                    None,
                    convert::rgb(0.1, 0.8, 0.2),
                );
                self.log_location(
                    |c| &c.reference_location,
                    REFERENCE_LOCATION,
                    &at,
                    ("reference", &t.reference),
                    None,
                    convert::rgb(0.6, 0.6, 0.6),
                );
            }
            Item::Accuracy(capture_ns, value) => {
                let bytes = value.to_string().into_bytes();
                self.channels.accuracy.log_with_meta(
                    &bytes,
                    foxglove::PartialMetadata::with_log_time(self.clock.unix_ns(capture_ns)),
                );
                self.count(ACCURACY);
            }
            Item::Stats(now_ns, stats) => {
                let bytes = convert::latency_table(&stats).to_string().into_bytes();
                self.channels.stats.log_with_meta(
                    &bytes,
                    foxglove::PartialMetadata::with_log_time(self.clock.unix_ns(now_ns)),
                );
                self.count(STATS);
            }
        }
    }

    /// Finishes the chunk on disk and publishes what the file now holds.
    fn flush(&mut self, progress: &Mutex<Progress>) {
        if let Some(m) = &self.mcap {
            if let Err(e) = m.flush() {
                progress.lock().expect("progress").error =
                    Some(format!("cannot flush the recording: {e}"));
                return;
            }
        }
        let mut p = progress.lock().expect("progress");
        p.messages = self.logged.clone();
        p.first_tick = self.first_tick;
        p.last_tick = self.last_tick;
    }

    fn run(&mut self, rx: Receiver<Item>, images: &AtomicUsize, progress: &Mutex<Progress>) {
        let mut flush_at = lodestar_stage::now_ns() + FLUSH_NS;
        loop {
            let wait = flush_at.saturating_sub(lodestar_stage::now_ns());
            match rx.recv_timeout(Duration::from_nanos(wait)) {
                Ok(item) => self.log(item, images),
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => break,
            }
            if lodestar_stage::now_ns() >= flush_at {
                self.flush(progress);
                flush_at = lodestar_stage::now_ns() + FLUSH_NS;
            }
        }
        if let Some(server) = self.server.take() {
            server.stop().wait_blocking();
        }
        let closed = self
            .mcap
            .take()
            .map(|m| m.close().map(|_| ()).map_err(|e| e.to_string()));
        self.flush(progress);
        let mut p = progress.lock().expect("progress");
        match closed {
            Some(Ok(())) => p.complete = true,
            Some(Err(e)) => p.error = Some(format!("cannot close the recording: {e}")),
            None => {}
        }
    }
}

/// The frame id of the estimate's LocationFix (the Map panel's legend).
const WORLD_FRAME_ESTIMATE: &str = "estimate";
