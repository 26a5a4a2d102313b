//! Delivery latency of `wavecrab bench`: wavecrab's IPC layer, raw iceoryx2 and a Unix
//! datagram socket, each to its own receiving process (`wavecrab bench-peer`), measured in
//! short interleaved rounds.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::UnixDatagram;
use std::path::PathBuf;
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use iceoryx2::prelude::*;
use wavecrab_messages::ipc::Stack;
use wavecrab_messages::{mono_ns, Setpoints, Topic};
use wavecrab_rt::{FixedRate, RtRequest};

/// Messages per round: one transport's turn, 5 ms at [`RATE_HZ`]. Short turns keep the
/// transports' measurements within milliseconds of each other, so a burst of the machine's
/// noise (a stall, another tenant's slice) reaches every transport rather than one: with
/// turns of 50 messages (25 ms), woken delivery's per-group p99 ratios spread about three
/// times as widely in `--quick` (interquartile range 0.36, against 0.08-0.15).
pub const ROUND_N: usize = 10;

/// The rate messages are sent at, Hz: a control loop's (the stack runs at 500 Hz to 2 kHz),
/// far below what any of the transports carries.
pub const RATE_HZ: f64 = 2000.0;

/// Warm-up messages per transport before the first round (the first samples map shared
/// memory and fault in pages), not counted.
const WARM_UP_N: usize = 50;

/// A receiving process and the sending half that talks to it.
struct Peer {
    transport: &'static str,
    child: Child,
    stdin: Option<ChildStdin>,
    out: BufReader<ChildStdout>,
    sender: Sender,
    seq: u64,
}

impl Peer {
    fn start(transport: &'static str, mode: &str, peer_cpu: usize, priority: i32) -> anyhow::Result<Self> {
        static N: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let k = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let instance = format!("bp-{}-{k}-{transport}-{mode}", std::process::id());
        let me = std::env::current_exe().context("locating wavecrab")?;
        let mut child = Command::new(me)
            .args(["bench-peer", "--transport", transport, "--mode", mode, "--instance", &instance])
            .args(["--cpu", &peer_cpu.to_string(), "--priority", &priority.to_string()])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .context("starting the bench peer")?;
        let stdin = child.stdin.take();
        let mut out = BufReader::new(child.stdout.take().context("peer stdout")?);
        let mut line = String::new();
        out.read_line(&mut line)?;
        if line.trim() != "ready" {
            let _ = child.kill();
            let _ = child.wait();
            bail!("bench peer ({transport}, {mode}) did not start: {line:?}");
        }
        let sender = Sender::open(transport, &instance)?;
        Ok(Self { transport, child, stdin, out, sender, seq: 0 })
    }

    /// One round: the peer receives `n` messages sent at [`RATE_HZ`]; their latencies, ns.
    fn round(&mut self, n: usize) -> anyhow::Result<Vec<u64>> {
        let t = self.transport;
        let stdin = self.stdin.as_mut().context("peer stdin")?;
        writeln!(stdin, "{n}").with_context(|| format!("bench peer ({t}) is gone"))?;
        let mut line = String::new();
        // The peer says "go" just before it starts waiting (or polling) for the round.
        self.out.read_line(&mut line)?;
        if line.trim() != "go" {
            bail!("bench peer ({t}) did not start its round: {line:?}");
        }
        let mut rate = FixedRate::new(RATE_HZ);
        for _ in 0..n {
            rate.wait();
            self.seq += 1;
            self.sender.send(self.seq)?;
        }
        line.clear();
        self.out.read_line(&mut line)?;
        let got: Vec<u64> =
            serde_json::from_str(line.trim()).with_context(|| format!("bench peer ({t}) result {:?}", line.trim()))?;
        if got.len() != n {
            bail!("bench peer ({t}) received {} of the round's {n} messages", got.len());
        }
        Ok(got)
    }

    fn finish(mut self) {
        drop(self.stdin.take());
        let _ = self.child.wait();
    }
}

/// Groups of delivery rounds measured by one sending process. Each set runs in a sending
/// process of its own (`wavecrab bench-sender`), started afresh with fresh receivers and
/// fresh shared memory: a process's layout (its pages' placement in the caches, the
/// segments' addresses) is drawn once per process, and on this VM one draw moved a whole
/// run's busy-poll p50 ratio by 9 % while new receivers and senders in the same process did
/// not. Several draws per run turn that into noise the median sees.
pub const SET_GROUPS: usize = 4;

/// What one delivery measurement runs: the arguments of `wavecrab bench-sender`.
#[derive(Clone, Debug, clap::Args)]
pub struct Delivery {
    /// How the receivers wait: `event` (woken) or `poll` (busy-polling).
    #[arg(long)]
    pub mode: String,
    /// Groups of latencies per transport.
    #[arg(long)]
    pub groups: usize,
    /// Messages per group and transport.
    #[arg(long)]
    pub group_n: usize,
    /// CPU of the receiving processes.
    #[arg(long = "cpu")]
    pub peer_cpu: usize,
    /// CPU of the sending process.
    #[arg(long)]
    pub send_cpu: usize,
    /// SCHED_FIFO priority of the receivers (0: none).
    #[arg(long, default_value_t = 0)]
    pub priority: i32,
}

/// [`interleaved_delivery`] of every transport in [`super::TRANSPORTS`], `d.groups` groups
/// in sets of [`SET_GROUPS`], each set measured by its own sending process.
pub(super) fn delivery_in_sets(d: &Delivery) -> anyhow::Result<BTreeMap<&'static str, Vec<Vec<u64>>>> {
    let me = std::env::current_exe().context("locating wavecrab")?;
    let mut out: BTreeMap<&'static str, Vec<Vec<u64>>> = super::TRANSPORTS.iter().map(|t| (*t, Vec::new())).collect();
    let mut left = d.groups;
    while left > 0 {
        let g = left.min(SET_GROUPS);
        let run = Command::new(&me)
            .args(["bench-sender", "--mode", &d.mode, "--groups", &g.to_string(), "--group-n", &d.group_n.to_string()])
            .args(["--cpu", &d.peer_cpu.to_string(), "--send-cpu", &d.send_cpu.to_string()])
            .args(["--priority", &d.priority.to_string()])
            .stdin(Stdio::null())
            .stderr(Stdio::inherit())
            .output()
            .context("starting the bench sender")?;
        if !run.status.success() {
            bail!("bench sender ({}, {g} groups) failed: {}", d.mode, run.status);
        }
        let mut got: BTreeMap<String, Vec<Vec<u64>>> =
            serde_json::from_slice(&run.stdout).context("bench sender: its result")?;
        for (t, all) in &mut out {
            let set = got.remove(*t).with_context(|| format!("bench sender: no {t} latencies"))?;
            if set.len() != g {
                bail!("bench sender: {} of {g} groups of {t} latencies", set.len());
            }
            all.extend(set);
        }
        left -= g;
    }
    Ok(out)
}

/// `wavecrab bench-sender`: one set of [`delivery_in_sets`], printed as one JSON object
/// (transport to groups of latencies, ns).
pub fn run_sender(d: &Delivery) -> anyhow::Result<()> {
    if !super::MODES.contains(&d.mode.as_str()) {
        bail!("--mode {}: one of {:?}", d.mode, super::MODES);
    }
    let got = interleaved_delivery(&super::TRANSPORTS, d)?;
    println!("{}", serde_json::to_string(&got)?);
    Ok(())
}

/// Latencies of the transports in `order`, ns: `groups` groups of `group_n` messages each
/// per transport. The messages go in rounds of [`ROUND_N`], one transport after the other
/// (the order, then reversed: A B C C B A ...), each to a receiving process that stays up for
/// the whole set and waits, blocked, while it is not its turn. A shared machine's drifts
/// (another tenant, frequency, cache) then hit every transport alike, and a group's ratio
/// compares samples taken within the same stretch of time.
fn interleaved_delivery(order: &[&'static str], d: &Delivery) -> anyhow::Result<BTreeMap<&'static str, Vec<Vec<u64>>>> {
    let _ = core_affinity::set_for_current(core_affinity::CoreId { id: d.send_cpu });
    let mut peers = Vec::new();
    for t in order {
        peers.push(Peer::start(t, &d.mode, d.peer_cpu, d.priority)?);
    }
    // Let the connections settle, then warm each path up.
    std::thread::sleep(Duration::from_millis(200));
    for p in &mut peers {
        p.round(WARM_UP_N)?;
    }
    let rounds = d.group_n.div_ceil(ROUND_N).max(1);
    let mut out: BTreeMap<&'static str, Vec<Vec<u64>>> = order.iter().map(|t| (*t, Vec::new())).collect();
    let mut k = 0usize;
    for _ in 0..d.groups {
        let mut group: Vec<Vec<u64>> = vec![Vec::with_capacity(rounds * ROUND_N); peers.len()];
        for _ in 0..rounds {
            let mut idx: Vec<usize> = (0..peers.len()).collect();
            if k % 2 == 1 {
                idx.reverse();
            }
            k += 1;
            for i in idx {
                group[i].extend(peers[i].round(ROUND_N)?);
            }
        }
        for (p, g) in peers.iter().zip(group) {
            out.get_mut(p.transport).expect("listed").push(g);
        }
    }
    for p in peers {
        p.finish();
    }
    Ok(out)
}

fn uds_path(instance: &str) -> PathBuf {
    std::env::temp_dir().join(format!("wavecrab-{instance}.sock"))
}

type RawPub = iceoryx2::port::publisher::Publisher<ipc::Service, Setpoints, ()>;
type RawSub = iceoryx2::port::subscriber::Subscriber<ipc::Service, Setpoints, ()>;

fn raw_node(instance: &str, who: &str) -> anyhow::Result<Node<ipc::Service>> {
    wavecrab_messages::ipc::quiet_iceoryx2();
    let name = NodeName::new(&format!("raw-{instance}-{who}")).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    NodeBuilder::new()
        .name(&name)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("iceoryx2 node: {e:?}"))
}

fn raw_services(
    node: &Node<ipc::Service>,
    instance: &str,
) -> anyhow::Result<(
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, Setpoints, ()>,
    iceoryx2::service::port_factory::event::PortFactory<ipc::Service>,
)> {
    let sn: ServiceName =
        format!("raw/{instance}/setpoints").as_str().try_into().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let en: ServiceName = format!("raw/{instance}/wakeup").as_str().try_into().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let ps = node
        .service_builder(&sn)
        .publish_subscribe::<Setpoints>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(wavecrab_messages::ipc::BUFFER)
        .history_size(0)
        // The same settings as the stack's setpoints service.
        .max_publishers(4)
        .max_subscribers(Topic::Setpoints.reader_slots())
        .open_or_create()
        .map_err(|e| anyhow::anyhow!("raw iceoryx2 service: {e:?}"))?;
    let ev = node
        .service_builder(&en)
        .event()
        .max_notifiers(8)
        .max_listeners(Topic::Setpoints.reader_slots())
        .open_or_create()
        .map_err(|e| anyhow::anyhow!("raw iceoryx2 event: {e:?}"))?;
    Ok((ps, ev))
}

/// The sending half.
pub enum Sender {
    /// wavecrab's IPC layer.
    Wavecrab {
        /// The publisher.
        publisher: wavecrab_messages::ipc::Pub<Setpoints>,
        /// Keeps the node alive; dropped after the port (fields drop in order: a node
        /// dropped before its ports leaves its directory under the iceoryx2 root).
        _stack: Stack,
    },
    /// iceoryx2 directly.
    Raw {
        /// The publisher.
        publisher: RawPub,
        /// Its wake-up.
        notifier: iceoryx2::port::notifier::Notifier<ipc::Service>,
        /// Keeps the node alive; dropped after the ports, as above.
        _node: Node<ipc::Service>,
    },
    /// A Unix datagram socket.
    Uds(UnixDatagram, PathBuf),
}

impl Sender {
    /// Connects to the peer of `instance`.
    pub fn open(transport: &str, instance: &str) -> anyhow::Result<Self> {
        Ok(match transport {
            "wavecrab" => {
                let stack = Stack::open_with(instance, "bench-send", false)?;
                let publisher = stack.publisher::<Setpoints>(Topic::Setpoints)?;
                Sender::Wavecrab { _stack: stack, publisher }
            }
            "iceoryx2" => {
                let node = raw_node(instance, "send")?;
                let (ps, ev) = raw_services(&node, instance)?;
                let publisher = ps.publisher_builder().create().map_err(|e| anyhow::anyhow!("{e:?}"))?;
                let notifier = ev.notifier_builder().create().map_err(|e| anyhow::anyhow!("{e:?}"))?;
                Sender::Raw { _node: node, publisher, notifier }
            }
            _ => Sender::Uds(UnixDatagram::unbound()?, uds_path(instance)),
        })
    }

    /// Sends message `seq`, stamped now.
    pub fn send(&self, seq: u64) -> anyhow::Result<()> {
        let sp = Setpoints { tick: seq, ..Setpoints::default() };
        match self {
            Sender::Wavecrab { publisher, .. } => publisher.send(&sp)?,
            Sender::Raw { publisher, notifier, .. } => {
                let s = publisher.loan_uninit().map_err(|e| anyhow::anyhow!("{e:?}"))?;
                let mut v = sp;
                v.publish_mono_ns = mono_ns();
                s.write_payload(v).send().map_err(|e| anyhow::anyhow!("{e:?}"))?;
                notifier.notify().map_err(|e| anyhow::anyhow!("{e:?}"))?;
            }
            Sender::Uds(sock, path) => {
                // A datagram of the payload's size: the stamp, then zeros.
                let mut buf = [0u8; core::mem::size_of::<Setpoints>()];
                buf[..8].copy_from_slice(&mono_ns().to_le_bytes());
                buf[8..16].copy_from_slice(&seq.to_le_bytes());
                sock.send_to(&buf, path)?;
            }
        }
        Ok(())
    }
}

/// The receiving end of one transport.
enum Receiver {
    // The node last: fields drop in order, and a node dropped before its ports leaves its
    // directory under the iceoryx2 root.
    Wavecrab { sub: wavecrab_messages::ipc::Sub<Setpoints>, _stack: Stack },
    Raw { sub: RawSub, listener: Option<iceoryx2::port::listener::Listener<ipc::Service>>, _node: Node<ipc::Service> },
    Uds(UnixDatagram, PathBuf),
}

impl Receiver {
    fn open(transport: &str, instance: &str, poll: bool) -> anyhow::Result<Self> {
        Ok(match transport {
            "wavecrab" => {
                let stack = Stack::open_with(instance, "bench-recv", false)?;
                let sub = if poll {
                    stack.polled_subscriber::<Setpoints>(Topic::Setpoints)?
                } else {
                    stack.subscriber::<Setpoints>(Topic::Setpoints)?
                };
                Receiver::Wavecrab { _stack: stack, sub }
            }
            "iceoryx2" => {
                let node = raw_node(instance, "recv")?;
                let (ps, ev) = raw_services(&node, instance)?;
                let sub: RawSub = ps.subscriber_builder().create().map_err(|e| anyhow::anyhow!("{e:?}"))?;
                let listener = if poll {
                    None
                } else {
                    Some(ev.listener_builder().create().map_err(|e| anyhow::anyhow!("{e:?}"))?)
                };
                Receiver::Raw { _node: node, sub, listener }
            }
            _ => {
                let path = uds_path(instance);
                let _ = std::fs::remove_file(&path);
                let sock = UnixDatagram::bind(&path)?;
                if poll {
                    sock.set_nonblocking(true)?;
                } else {
                    sock.set_read_timeout(Some(Duration::from_millis(100)))?;
                }
                Receiver::Uds(sock, path)
            }
        })
    }

    /// Receives until `h` holds `n` latencies (ns) or `deadline` passes.
    fn take(&mut self, n: usize, poll: bool, deadline: Instant, h: &mut Vec<u64>) -> anyhow::Result<()> {
        let mut record = |publish_mono_ns: u64| h.push(mono_ns().saturating_sub(publish_mono_ns).max(1));
        let mut got = 0;
        while got < n && Instant::now() < deadline {
            match self {
                Receiver::Wavecrab { sub, .. } => {
                    if !poll {
                        sub.wait(Duration::from_millis(100))?;
                    }
                    while let Some(s) = sub.try_recv()? {
                        record(s.publish_mono_ns);
                        got += 1;
                    }
                }
                Receiver::Raw { sub, listener, .. } => {
                    if let Some(l) = listener {
                        if let Ok(Some(_)) = l.timed_wait_one(Duration::from_millis(100)) {
                            while let Ok(Some(_)) = l.try_wait_one() {}
                        }
                    }
                    while let Ok(Some(s)) = sub.receive() {
                        record(s.payload().publish_mono_ns);
                        got += 1;
                    }
                }
                Receiver::Uds(sock, _) => {
                    let mut buf = [0u8; core::mem::size_of::<Setpoints>()];
                    if let Ok(len) = sock.recv(&mut buf) {
                        if len >= 8 {
                            let mut stamp = [0u8; 8];
                            stamp.copy_from_slice(&buf[..8]);
                            record(u64::from_le_bytes(stamp));
                            got += 1;
                        }
                    }
                }
            }
        }
        Ok(())
    }
}

impl Drop for Receiver {
    fn drop(&mut self) {
        if let Receiver::Uds(_, path) = self {
            let _ = std::fs::remove_file(path);
        }
    }
}

/// `wavecrab bench-peer`: prints `ready`, then for each count N read from standard input
/// prints `go`, receives N messages and prints the latency of each, ns, as one JSON array;
/// ends at the end of its input. Between rounds it waits on its input, so a busy-polling peer
/// spins only during its own turn.
pub fn run(transport: &str, mode: &str, instance: &str, cpu: usize, priority: i32) -> anyhow::Result<()> {
    let poll = mode == "poll";
    // Woken: deployed like the servo bridge, at SCHED_FIFO. Busy-polling: pinned to its own
    // core at normal priority (a FIFO task that never sleeps is throttled by the kernel's
    // real-time bandwidth limit, 50 ms in every second by default).
    let _ = wavecrab_rt::preflight(&RtRequest {
        fifo_priority: (priority > 0 && !poll).then_some(priority),
        cpu: poll.then_some(cpu),
        lock_memory: false,
        prefault_stack_bytes: 0,
    });
    let mut receiver = Receiver::open(transport, instance, poll)?;
    println!("ready");
    let mut h: Vec<u64> = Vec::new();
    for line in std::io::stdin().lock().lines() {
        let line = line?;
        let n: usize = line.trim().parse().with_context(|| format!("bench-peer: a round's count, got {line:?}"))?;
        h.clear();
        h.reserve(n);
        println!("go");
        receiver.take(n, poll, Instant::now() + Duration::from_secs(10), &mut h)?;
        println!("{}", serde_json::to_string(&h)?);
    }
    Ok(())
}
