//! One-way latency, publisher → subscriber in two processes, for 1 KB, 100 KB and 1.5 MB
//! payloads, side by side in one run:
//!
//! - `bus/<size>` ours: the robohitch bus (iceoryx2, zero-copy), the subscriber sleeping on the
//!   topic's event listener (what the processes do);
//! - `bus/<size>/poll` ours: the same bus, the subscriber busy-polling `receive()`;
//! - `bus/<size>` `uds-serde`: the copying baseline — a Unix stream socket, the payload
//!   serialized into a buffer, written, read and deserialized into a struct on the other side.
//!
//! Latency runs from "payload ready in the publisher" (after the fill, before send or
//! serialization) to "payload usable in the subscriber" (sample in hand / struct deserialized),
//! both CLOCK_MONOTONIC. Publisher on CPU 0, subscriber on CPU 1.

use crate::harness::{Results, Series};
use anyhow::{bail, Context as _};
use hdrhistogram::serialization::{Deserializer, Serializer, V2Serializer};
use hdrhistogram::Histogram;
use hitch_bus::testing::TestDomain;
use hitch_bus::Bus;
use iceoryx2::prelude::ZeroCopySend;
use rt_config::clock::monotonic_ns;
use rt_config::BusConfig;
use shared_types::{Message, MsgHeader, ProcessId};
use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::PathBuf;
use std::process::Command;
use std::time::{Duration, Instant};

/// The subscriber side of one configuration (`hitch-bench bus-sub`, a second process).
#[derive(Debug, Clone, clap::Args)]
pub struct SubArgs {
    #[arg(long)]
    pub transport: String,
    #[arg(long)]
    pub size: usize,
    #[arg(long)]
    pub samples: u64,
    #[arg(long, action = clap::ArgAction::Set)]
    pub pin: bool,
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long)]
    pub prefix: String,
    #[arg(long)]
    pub root: PathBuf,
}

/// The publisher's settings.
#[derive(Debug, Clone)]
pub struct BusOpts {
    pub samples: u64,
    pub rate_hz: f64,
    pub pin: bool,
}

const TOPIC: &str = "robohitch/bench/latency";

macro_rules! payload {
    ($name:ident, $tn:literal, $total:expr) => {
        #[repr(C)]
        #[derive(ZeroCopySend)]
        #[type_name($tn)]
        pub struct $name {
            pub header: MsgHeader,
            pub data: [u8; $total - core::mem::size_of::<MsgHeader>()],
        }
        impl core::fmt::Debug for $name {
            fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
                write!(f, "{}({:?})", $tn, self.header)
            }
        }
        unsafe impl Message for $name {
            const TYPE_NAME: &'static str = $tn;
            const SUBSCRIBER_BUFFER: usize = 4;
            const MAX_PUBLISHERS: usize = 1;
            fn header(&self) -> &MsgHeader {
                &self.header
            }
            fn header_mut(&mut self) -> &mut MsgHeader {
                &mut self.header
            }
        }
    };
}
payload!(Payload1K, "robohitch.bench.Payload1K", 1024);
payload!(Payload100K, "robohitch.bench.Payload100K", 100 * 1024);
payload!(Payload1500K, "robohitch.bench.Payload1500K", 1_536_000);

fn pin_to(cpu: usize) {
    let cfg = rt_config::RtConfig { priority: 0, cpus: vec![cpu], lock_memory: false };
    let r = rt_config::rt::apply(&cfg);
    for w in r.warnings {
        eprintln!("warning: {w}");
    }
}

fn new_hist() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 10_000_000_000, 3).expect("histogram bounds")
}

// ---------------------------------------------------------------- subscriber side

fn sub_iox<T: Message>(bus: &Bus, n: u64, event: bool, ready: &std::path::Path) -> anyhow::Result<Histogram<u64>> {
    let sub = bus.subscriber::<T>(TOPIC)?;
    std::fs::write(ready, b"ready")?;
    let mut h = new_hist();
    let mut got = 0;
    let deadline = Instant::now() + Duration::from_secs(120);
    while got < n && Instant::now() < deadline {
        if event {
            sub.wait(Duration::from_millis(100))?;
        }
        while let Some(s) = sub.receive()? {
            let t = monotonic_ns();
            let hdr = Message::header(s.payload());
            h.saturating_record(t.saturating_sub(hdr.t_publish_ns).max(1));
            got += 1;
        }
    }
    Ok(h)
}

fn sub_uds(size: usize, n: u64, sock: &std::path::Path, ready: &std::path::Path) -> anyhow::Result<Histogram<u64>> {
    let _ = std::fs::remove_file(sock);
    let listener = UnixListener::bind(sock)?;
    std::fs::write(ready, b"ready")?;
    let (mut stream, _) = listener.accept()?;
    let mut h = new_hist();
    let mut wire = vec![0u8; 20 + size];
    // The deserialized message lives in its own buffer, as a decoded struct would.
    let mut decoded = vec![0u8; size].into_boxed_slice();
    for _ in 0..n {
        stream.read_exact(&mut wire[..20])?;
        let seq = u64::from_le_bytes(wire[0..8].try_into()?);
        let t_send = u64::from_le_bytes(wire[8..16].try_into()?);
        let len = u32::from_le_bytes(wire[16..20].try_into()?) as usize;
        if len != size {
            bail!("frame length {len} != {size}");
        }
        stream.read_exact(&mut wire[20..20 + len])?;
        decoded.copy_from_slice(&wire[20..20 + len]);
        let t = monotonic_ns();
        let _ = seq;
        h.saturating_record(t.saturating_sub(t_send).max(1));
    }
    Ok(h)
}

pub fn subscriber(args: &SubArgs) -> anyhow::Result<()> {
    if args.pin {
        pin_to(1);
    }
    let out = args.out.clone();
    let ready = out.with_extension("ready");
    let size = args.size;
    let transport = args.transport.clone();
    let h = if transport == "uds" {
        sub_uds(size - core::mem::size_of::<MsgHeader>(), args.samples, &out.with_extension("sock"), &ready)?
    } else {
        let cfg = BusConfig { prefix: args.prefix.clone(), root_path: args.root.clone() };
        let bus = Bus::open(&cfg, "bench-sub", ProcessId::Bench)?;
        let event = transport == "iox-event";
        match size {
            1024 => sub_iox::<Payload1K>(&bus, args.samples, event, &ready)?,
            102_400 => sub_iox::<Payload100K>(&bus, args.samples, event, &ready)?,
            _ => sub_iox::<Payload1500K>(&bus, args.samples, event, &ready)?,
        }
    };
    let mut buf = Vec::new();
    V2Serializer::new().serialize(&h, &mut buf).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    std::fs::write(&out, buf)?;
    Ok(())
}

// ---------------------------------------------------------------- publisher side

fn wait_ready(path: &std::path::Path) -> anyhow::Result<()> {
    let t0 = Instant::now();
    while !path.exists() {
        if t0.elapsed() > Duration::from_secs(20) {
            bail!("subscriber did not get ready");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    // Let the subscriber's connection settle before the first sample.
    std::thread::sleep(Duration::from_millis(100));
    Ok(())
}

fn pub_iox<T: Message>(bus: &Bus, n: u64, period: Duration, data_len: usize) -> anyhow::Result<()>
where
    T: HasData,
{
    let mut p = bus.publisher::<T>(TOPIC)?;
    let mut next = Instant::now();
    // A few extra messages so the subscriber's count is reached even if one is overwritten.
    for i in 0..n + 5 {
        next += period;
        while Instant::now() < next {
            std::hint::spin_loop();
        }
        // The fill runs before the bus stamps t_publish_ns just ahead of send().
        p.publish(|m| m.data_mut()[..data_len].fill(i as u8))?;
    }
    Ok(())
}

trait HasData {
    fn data_mut(&mut self) -> &mut [u8];
}
impl HasData for Payload1K {
    fn data_mut(&mut self) -> &mut [u8] {
        &mut self.data
    }
}
impl HasData for Payload100K {
    fn data_mut(&mut self) -> &mut [u8] {
        &mut self.data
    }
}
impl HasData for Payload1500K {
    fn data_mut(&mut self) -> &mut [u8] {
        &mut self.data
    }
}

fn pub_uds(size: usize, n: u64, period: Duration, sock: &std::path::Path) -> anyhow::Result<()> {
    let mut stream = UnixStream::connect(sock)?;
    let mut source = vec![0u8; size];
    let mut wire = Vec::with_capacity(20 + size);
    let mut next = Instant::now();
    for i in 0..n {
        next += period;
        while Instant::now() < next {
            std::hint::spin_loop();
        }
        source.fill(i as u8);
        let seq = i + 1;
        let t = monotonic_ns();
        wire.clear();
        wire.extend_from_slice(&seq.to_le_bytes());
        wire.extend_from_slice(&t.to_le_bytes());
        wire.extend_from_slice(&(size as u32).to_le_bytes());
        wire.extend_from_slice(&source);
        stream.write_all(&wire)?;
    }
    Ok(())
}


fn run_one(args: &BusOpts, size: usize, transport: &'static str, dir: &std::path::Path) -> anyhow::Result<Histogram<u64>> {
    let domain = TestDomain::new("bench");
    let out = dir.join(format!("{transport}-{size}.hdr"));
    let ready = out.with_extension("ready");
    let _ = std::fs::remove_file(&ready);
    let mut child = Command::new(std::env::current_exe()?)
        .args(["bus-sub", "--transport", transport, "--size", &size.to_string()])
        .args(["--samples", &args.samples.to_string(), "--pin", &args.pin.to_string()])
        .arg("--out")
        .arg(&out)
        .arg("--prefix")
        .arg(&domain.cfg.prefix)
        .arg("--root")
        .arg(&domain.cfg.root_path)
        .spawn()?;
    let period = Duration::from_secs_f64(1.0 / args.rate_hz);
    if transport == "uds" {
        wait_ready(&ready)?;
        pub_uds(size - core::mem::size_of::<MsgHeader>(), args.samples, period, &out.with_extension("sock"))?;
    } else {
        let bus = Bus::open(&domain.cfg, "bench-pub", ProcessId::Bench)?;
        // Open the service before the subscriber so both agree on it.
        wait_ready(&ready)?;
        let data = size - core::mem::size_of::<MsgHeader>();
        match size {
            1024 => pub_iox::<Payload1K>(&bus, args.samples, period, data)?,
            102_400 => pub_iox::<Payload100K>(&bus, args.samples, period, data)?,
            _ => pub_iox::<Payload1500K>(&bus, args.samples, period, data)?,
        }
        // The subscriber ends after `samples` messages.
        let status = child.wait()?;
        if !status.success() {
            bail!("subscriber failed: {status}");
        }
        drop(bus);
        let bytes = std::fs::read(&out)?;
        let h: Histogram<u64> = Deserializer::new().deserialize(&mut bytes.as_slice()).map_err(|e| anyhow::anyhow!("{e:?}"))?;
        return Ok(h);
    }
    let status = child.wait()?;
    if !status.success() {
        bail!("subscriber failed: {status}");
    }
    let bytes = std::fs::read(&out)?;
    let h: Histogram<u64> = Deserializer::new().deserialize(&mut bytes.as_slice()).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    Ok(h)
}


fn human(size: usize) -> &'static str {
    match size {
        1024 => "1KB",
        102_400 => "100KB",
        _ => "1.5MB",
    }
}

/// Every payload size × transport, into `res`.
pub fn run(res: &mut Results, args: &BusOpts) -> anyhow::Result<()> {
    if args.pin {
        pin_to(0);
    }
    let dir = tempfile::tempdir()?;
    res.notes.push(format!("bus: {} samples per row at {} Hz, two processes{}", args.samples, args.rate_hz, if args.pin { ", pinned to CPUs 0/1" } else { "" }));
    for size in [1024usize, 102_400, 1_536_000] {
        for t in ["iox-event", "iox-poll", "uds"] {
            let r = run_one(args, size, t, dir.path()).with_context(|| format!("bus {t} {size} B"))?;
            let name = match t {
                "iox-poll" => format!("bus/{}/poll", human(size)),
                _ => format!("bus/{}", human(size)),
            };
            let mut extra = serde_json::Map::new();
            extra.insert("payload_bytes".into(), size.into());
            // One interval: the subscriber measured in its own process.
            let series = Series::from_histogram(r, args.samples as f64 / args.rate_hz);
            res.add(&name, if t == "uds" { "uds-serde" } else { "ours" }, series, extra);
        }
        let n = format!("bus/{}", human(size));
        if size < 1_000_000 {
            // Both sides wake a sleeping subscriber: the ratio is two scheduler wake-ups, whose
            // median moved 1.3-1.6x between four --quick runs on the 2-core VM (bench/README.md),
            // more than the guard's 1.5x can tell from a regression. The 1.5 MB copy is guarded.
            res.pair_unguarded(&n, &n, "uds-serde", "wake-up bound: run-to-run spread 1.3-1.6x here");
        } else {
            res.pair(&n, &n, "uds-serde");
        }
        res.pair(&format!("{n}/poll"), &n, "uds-serde");
    }
    Ok(())
}
