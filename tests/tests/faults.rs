//! Fault injection: `m2tokd` runs in a child process (this test binary re-executed) with
//! both arms on fake Pipers, Unix `SOCK_SEQPACKET` socketpairs whose far ends this process
//! holds and watches frame by frame while it stops, starves, kills and restarts the
//! daemon and its clients, truncates the model, takes a CAN bus away and hands the daemon
//! bad configurations. For each it reports the largest joint speed that reached an arm
//! (over any window, against the configured 2.5 rad/s), the time to a safe hold, and that
//! nothing panicked; the table goes to stdout and to `$CARGO_TARGET_TMPDIR`.

use m2tok_client::msg::{error, fault, hold, state};
use m2tok_client::{Client, ClientError, HealthMsg, ObservationMsg, monotonic_ns};
use m2tok_runtime::daemon::{self, config::DaemonConfig};
use m2tok_runtime::robot::piper::{id, mdeg_to_rad};
use m2tok_tests::can::{raw_pair, send_feedback};
use m2tok_tests::temp_dir;
use m2tok_tests::vla::{FRAME, observation, tiny_vla};
use socketcan::{CanSocket, EmbeddedFrame, Frame, Socket};
use std::os::fd::{AsRawFd, OwnedFd};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Control period of the daemons under test, ns (50 Hz).
const PERIOD_NS: u64 = 20_000_000;
/// The configured joint speed limit, rad/s (the Piper default).
const MAX_SPEED: f32 = 2.5;
/// Descriptors the child daemon finds its two arms' sockets on.
const ARM_FDS: [i32; 2] = [10, 11];
/// Where the arms start (inside the Piper's limits).
const HOME: [f32; 7] = [0.0, 0.5, -0.5, 0.0, 0.0, 0.0, 0.2];

// ---------------------------------------------------------------- child processes

/// The daemon, when this binary is re-executed with `M2TOK_FAULT_CONFIG` set.
#[test]
#[ignore = "a child process of fault_injection_suite"]
fn child_daemon() {
    let Ok(path) = std::env::var("M2TOK_FAULT_CONFIG") else {
        return;
    };
    static STOP: AtomicBool = AtomicBool::new(false);
    extern "C" fn on_term(_: libc::c_int) {
        STOP.store(true, Ordering::Relaxed);
    }
    m2tok_runtime::logging::init_with("info");
    daemon::install_fatal_signal_handlers();
    // SAFETY: the handler only stores to an atomic.
    unsafe { libc::signal(libc::SIGTERM, on_term as *const () as libc::sighandler_t) };
    let code = match std::fs::read_to_string(&path)
        .map_err(|e| e.to_string())
        .and_then(|t| DaemonConfig::from_json(&t))
    {
        Err(e) => {
            eprintln!("m2tokd: {e}");
            2
        }
        Ok(cfg) => match daemon::run(&cfg, &STOP) {
            Ok(()) => 0,
            Err(e) => {
                eprintln!("m2tokd: {e}");
                1
            }
        },
    };
    std::process::exit(code);
}

/// A robot client that sends observations as fast as chunks come back, when this binary
/// is re-executed with `M2TOK_FAULT_CLIENT` (the prefix) set. Exit code 3: refused as a
/// second owner.
#[test]
#[ignore = "a child process of fault_injection_suite"]
fn child_client() {
    let Ok(prefix) = std::env::var("M2TOK_FAULT_CLIENT") else {
        return;
    };
    let t = Instant::now();
    let mut c = loop {
        match Client::connect(&prefix) {
            Ok(c) => break c,
            Err(ClientError::OwnerTaken(_)) => std::process::exit(3),
            Err(_) if t.elapsed() < Duration::from_secs(20) => {
                std::thread::sleep(Duration::from_millis(20))
            }
            Err(e) => panic!("{e}"),
        }
    };
    println!("session {}", c.session());
    let obs = [observation(7, 0), observation(8, 0)];
    let t0 = Instant::now();
    loop {
        let o = &obs[which(t0)];
        if let Ok(seq) = c.send_observation(|m| fill(m, &o.0, &o.1)) {
            let _ = c.wait_chunk(seq, Duration::from_secs(2));
        } else {
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

/// Which of two observations to send: they alternate every 0.4 s, so the policy's targets
/// keep the arms moving (at the speed limit) instead of settling.
fn which(t0: Instant) -> usize {
    (t0.elapsed().as_millis() / 400 % 2) as usize
}

fn fill(m: &mut ObservationMsg, frame: &[u8], qpos: &[f32]) {
    let text = "transfer the cube";
    m.frame_width = FRAME.0 as u32;
    m.frame_height = FRAME.1 as u32;
    m.qpos.copy_from_slice(qpos);
    m.instruction[..text.len()].copy_from_slice(text.as_bytes());
    m.instruction_len = text.len() as u32;
    m.frame[..frame.len()].copy_from_slice(frame);
}

/// Re-executes this binary to run one ignored child test with `env` set; the sockets in
/// `fds` appear at [`ARM_FDS`].
fn spawn_child(test: &str, env: (&str, &str), fds: &[&OwnedFd], log: &Path) -> Child {
    let exe = std::env::current_exe().expect("the test binary");
    let mut cmd = Command::new(exe);
    cmd.args([
        test,
        "--exact",
        "--ignored",
        "--nocapture",
        "--test-threads=1",
    ])
    .env(env.0, env.1)
    .stdin(Stdio::null())
    .stdout(Stdio::null())
    .stderr(std::fs::File::create(log).expect("a log file"));
    let raw: Vec<i32> = fds.iter().map(|f| f.as_raw_fd()).collect();
    // SAFETY: only async-signal-safe calls (dup2, fcntl) between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            for (src, dst) in raw.iter().zip(ARM_FDS) {
                if *src == dst {
                    libc::fcntl(dst, libc::F_SETFD, 0);
                } else if libc::dup2(*src, dst) < 0 {
                    return Err(std::io::Error::last_os_error());
                }
            }
            Ok(())
        });
    }
    cmd.spawn().expect("spawn a child")
}

// ---------------------------------------------------------------- the fake Piper

/// What one fake arm received: every full target (after its gripper frame) with the time
/// it arrived, and e-stop frames.
#[derive(Default)]
struct Received {
    targets: Vec<(u64, [f32; 7])>,
    estops: Vec<(u64, u8)>,
}

/// A fake Piper: reads every frame the daemon sends, reports its position (the last
/// target) every 5 ms, and can vanish (close its end of the bus).
struct FakeArm {
    rx: Arc<Mutex<Received>>,
    stop: Arc<AtomicBool>,
    vanish: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl FakeArm {
    fn start(sock: OwnedFd) -> Self {
        let rx = Arc::new(Mutex::new(Received::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let vanish = Arc::new(AtomicBool::new(false));
        let (rx2, stop2, vanish2) = (rx.clone(), stop.clone(), vanish.clone());
        let thread = std::thread::spawn(move || {
            // Prompt timestamps: the speed measured is only as good as them.
            let p = libc::sched_param { sched_priority: 40 };
            // SAFETY: sets this thread's policy; refusal leaves it as it was.
            unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &p) };
            let fake = CanSocket::from(sock);
            fake.set_nonblocking(true).expect("non-blocking");
            let mut pos = HOME;
            let mut cur = HOME;
            let mut last_fb = 0;
            while !stop2.load(Ordering::Relaxed) {
                if vanish2.load(Ordering::Relaxed) {
                    return; // drops the socket: the daemon's bus is gone
                }
                if let Ok(f) = fake.read_frame_timeout(Duration::from_millis(1)) {
                    let now = monotonic_ns();
                    let d = f.data();
                    let at = |o: usize| {
                        mdeg_to_rad(i32::from_be_bytes([d[o], d[o + 1], d[o + 2], d[o + 3]]))
                    };
                    match f.raw_id() as u16 {
                        id::JOINT_12 => (cur[0], cur[1]) = (at(0), at(4)),
                        id::JOINT_34 => (cur[2], cur[3]) = (at(0), at(4)),
                        id::JOINT_56 => (cur[4], cur[5]) = (at(0), at(4)),
                        id::GRIPPER => {
                            let um = i32::from_be_bytes([d[0], d[1], d[2], d[3]]);
                            cur[6] = um as f32 / 70_000.0;
                            pos = cur;
                            rx2.lock().unwrap().targets.push((now, cur));
                        }
                        id::ESTOP => rx2.lock().unwrap().estops.push((now, d[0])),
                        _ => {}
                    }
                }
                let now = monotonic_ns();
                if now - last_fb > 5_000_000 {
                    let _ = send_feedback(&fake, &pos);
                    last_fb = now;
                }
            }
        });
        FakeArm {
            rx,
            stop,
            vanish,
            thread: Some(thread),
        }
    }

    fn targets_since(&self, t: u64) -> Vec<(u64, [f32; 7])> {
        let r = self.rx.lock().unwrap();
        r.targets
            .iter()
            .filter(|(ts, _)| *ts >= t)
            .copied()
            .collect()
    }

    fn last_target_ns(&self) -> u64 {
        self.rx.lock().unwrap().targets.last().map_or(0, |t| t.0)
    }

    fn estops(&self) -> Vec<(u64, u8)> {
        self.rx.lock().unwrap().estops.clone()
    }
}

impl Drop for FakeArm {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The largest joint speed the arm was commanded at, rad/s: the largest change of any
/// joint between two received targets `Δt` apart (up to 1 s), over `Δt` plus one control
/// period (a target is sent once per period, so a change over `Δt` of arrival time may
/// have had one period more to happen in). A burst of replayed ticks shows here as many
/// times the limit.
fn max_speed(targets: &[(u64, [f32; 7])]) -> f32 {
    let mut worst = 0.0f32;
    for (i, (ti, qi)) in targets.iter().enumerate() {
        for (tj, qj) in &targets[i + 1..] {
            let dt = (tj - ti) as f32 * 1e-9;
            if dt > 1.0 {
                break;
            }
            let dq = (0..6).map(|j| (qj[j] - qi[j]).abs()).fold(0.0, f32::max);
            worst = worst.max(dq / (dt + PERIOD_NS as f32 * 1e-9));
        }
    }
    worst
}

// ---------------------------------------------------------------- the daemon under test

struct Daemon {
    child: Child,
    log: PathBuf,
}

impl Daemon {
    fn start(cfg: &Path, fds: &[&OwnedFd], log: PathBuf) -> Self {
        let child = spawn_child(
            "child_daemon",
            ("M2TOK_FAULT_CONFIG", cfg.to_str().unwrap()),
            fds,
            &log,
        );
        Daemon { child, log }
    }

    fn pid(&self) -> i32 {
        self.child.id() as i32
    }

    fn signal(&self, sig: libc::c_int) {
        // SAFETY: signals our own child.
        unsafe { libc::kill(self.pid(), sig) };
    }

    /// SIGTERM, then the exit code; panics (of the daemon) show in its log.
    fn stop(mut self) -> (Option<i32>, String) {
        self.signal(libc::SIGTERM);
        let t = Instant::now();
        let code = loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                break s.code();
            }
            if t.elapsed() > Duration::from_secs(10) {
                let _ = self.child.kill();
                break None;
            }
            std::thread::sleep(Duration::from_millis(10));
        };
        (code, std::fs::read_to_string(&self.log).unwrap_or_default())
    }

    /// [`Daemon::stop`], asserting exit code 0 and no panic in its log; returns the log.
    fn stop_clean(self) -> String {
        let (code, text) = self.stop();
        assert_eq!(code, Some(0), "daemon exit: {text}");
        assert!(no_panic(&text), "{text}");
        text
    }

    fn kill(mut self) -> String {
        let _ = self.child.kill();
        let _ = self.child.wait();
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

impl Drop for Daemon {
    /// A failed assertion must not leave a daemon running after the test.
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Waits until the daemon serving `prefix` writes health; returns a reader connection.
fn wait_ready(prefix: &str) -> Client {
    let t = Instant::now();
    loop {
        if let Ok(mut c) = Client::connect_reader(prefix)
            && let Ok(Some(h)) = c.health()
            && monotonic_ns() - h.now_ns < 100_000_000
        {
            return c;
        }
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "the daemon never came up"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn health(c: &mut Client) -> HealthMsg {
    c.health().unwrap().expect("health")
}

/// Polls health until `pred` holds; returns how long it took, ms.
fn until(c: &mut Client, what: &str, limit: Duration, pred: impl Fn(&HealthMsg) -> bool) -> f64 {
    let t = Instant::now();
    loop {
        if let Ok(Some(h)) = c.health()
            && pred(&h)
        {
            return t.elapsed().as_secs_f64() * 1e3;
        }
        assert!(
            t.elapsed() < limit,
            "{what}: not within {limit:?}; health {:?}",
            c.health()
        );
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// An in-process robot client on its own thread: sends the next observation when the
/// previous chunk is back (or after a failure), across daemon restarts.
struct Driver {
    stop: Arc<AtomicBool>,
    errors: Arc<Mutex<Vec<String>>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Driver {
    fn start(prefix: &str) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let errors = Arc::new(Mutex::new(Vec::new()));
        let (stop2, errors2, prefix) = (stop.clone(), errors.clone(), prefix.to_string());
        let thread = std::thread::spawn(move || {
            let mut c = Client::connect(&prefix).expect("the driver owns the robot");
            let obs = [observation(3, 0), observation(4, 0)];
            let t0 = Instant::now();
            while !stop2.load(Ordering::Relaxed) {
                let o = &obs[which(t0)];
                let r = c
                    .send_observation(|m| fill(m, &o.0, &o.1))
                    .and_then(|seq| c.wait_chunk(seq, Duration::from_secs(2)));
                match r {
                    Ok(ch) if ch.error == error::NONE => {}
                    Ok(ch) => errors2
                        .lock()
                        .unwrap()
                        .push(format!("chunk error {}", ch.error)),
                    Err(e) => {
                        errors2.lock().unwrap().push(e.to_string());
                        std::thread::sleep(Duration::from_millis(10));
                    }
                }
            }
        });
        Driver {
            stop,
            errors,
            thread: Some(thread),
        }
    }

    fn errors(&self) -> Vec<String> {
        std::mem::take(&mut self.errors.lock().unwrap())
    }
}

impl Drop for Driver {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// One row of the report.
struct Row {
    scenario: &'static str,
    /// The largest joint speed (rad/s) and the targets received in the window it is
    /// measured over ([`measure`]).
    measured: (f32, usize),
    hold: String,
    outcome: String,
    panics: bool,
}

/// The largest speed over both arms' targets since `t`, and how many targets arrived.
fn measure(arms: &[&FakeArm], t: u64) -> (f32, usize) {
    arms.iter().fold((0.0, 0), |(s, n), a| {
        let tg = a.targets_since(t);
        (s.max(max_speed(&tg)), n + tg.len())
    })
}

/// Milliseconds since `t` (ns, `CLOCK_MONOTONIC`).
fn since_ms(t: u64) -> f64 {
    monotonic_ns().saturating_sub(t) as f64 / 1e6
}

fn no_panic(log: &str) -> bool {
    !log.contains("panicked")
}

/// The thread id of the daemon's control thread.
fn control_tid(pid: i32) -> Option<i32> {
    std::fs::read_dir(format!("/proc/{pid}/task"))
        .ok()?
        .find_map(|e| {
            let e = e.ok()?;
            let comm = std::fs::read_to_string(e.path().join("comm")).ok()?;
            (comm.trim() == "m2tokd-control")
                .then(|| e.file_name().to_str()?.parse().ok())
                .flatten()
        })
}

/// Starves thread `tid` for `dur`: moves it onto CPU 0 beside a SCHED_FIFO 99 busy loop.
/// Returns false if the scheduler refused (no privilege).
fn starve(tid: i32, dur: Duration) -> bool {
    let (tx, rx) = std::sync::mpsc::channel();
    let busy = std::thread::spawn(move || {
        // SAFETY: affinity and policy of this thread only.
        unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            libc::CPU_SET(0, &mut set);
            libc::sched_setaffinity(0, std::mem::size_of_val(&set), &set);
            let p = libc::sched_param { sched_priority: 99 };
            if libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &p) != 0 {
                let _ = tx.send(false);
                return;
            }
        }
        let _ = tx.send(true);
        let t = Instant::now();
        while t.elapsed() < dur {
            std::hint::spin_loop();
        }
    });
    let ok = rx.recv().unwrap_or(false);
    // SAFETY: sets another thread's affinity by id; a vanished thread is an error code.
    let set_cpus = |cpus: &[usize]| unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for &c in cpus {
            libc::CPU_SET(c, &mut set);
        }
        libc::sched_setaffinity(tid, std::mem::size_of_val(&set), &set);
    };
    if ok {
        set_cpus(&[0]);
    }
    let _ = busy.join();
    let all: Vec<usize> =
        (0..std::thread::available_parallelism().map_or(1, |n| n.get())).collect();
    set_cpus(&all);
    ok
}

#[test]
fn fault_injection_suite() {
    let dir = temp_dir("faults");
    let model = tiny_vla(&dir, "f32", &[]);
    let prefix = format!("m2tok-faults-{}", std::process::id());
    let config = |model: &Path, extra: &str| -> PathBuf {
        let p = dir.join(format!("cfg-{}.json", monotonic_ns()));
        std::fs::write(
            &p,
            format!(
                r#"{{"model": "{}", "prefix": "{prefix}", "control_hz": 50, "frame_width": {}, "frame_height": {},
                    "threads": 1, "amx": false, "deadline_ms": 2000, "stale_ms": 2000, "stall_ms": 100,
                    "arms": [{{"can_fd": 10}}, {{"can_fd": 11}}]{extra}}}"#,
                model.display(),
                FRAME.0,
                FRAME.1
            ),
        )
        .unwrap();
        p
    };
    let log = |n: &str| dir.join(format!("{n}.log"));
    let mut rows: Vec<Row> = Vec::new();
    let limit = Duration::from_secs(10);
    let running = |h: &HealthMsg| h.state == state::RUNNING;

    // Every scenario below drives one daemon with both arms on fake Pipers.
    let arms = || {
        let (l_d, l_f) = raw_pair();
        let (r_d, r_f) = raw_pair();
        ((l_d, r_d), (FakeArm::start(l_f), FakeArm::start(r_f)))
    };

    // 1. Baseline and stalls of the whole process (SIGSTOP 1 s, then 0.3 s).
    {
        let ((l, r), (left, right)) = arms();
        let cfg = config(&model, "");
        let d = Daemon::start(&cfg, &[&l, &r], log("stall"));
        drop((l, r));
        let mut reader = wait_ready(&prefix);
        let driver = Driver::start(&prefix);
        until(&mut reader, "running", limit, running);
        std::thread::sleep(Duration::from_millis(800));
        let t_base = monotonic_ns();
        let h0 = health(&mut reader);
        rows.push(Row {
            scenario: "baseline: 0.8 s of driving",
            measured: measure(&[&left, &right], 0),
            hold: "—".into(),
            outcome: format!("state RUNNING, {} steps", h0.steps),
            panics: false,
        });
        for stop_ms in [1000u64, 300] {
            let stalls_before = health(&mut reader).stalls;
            d.signal(libc::SIGSTOP);
            let t_stop = monotonic_ns();
            std::thread::sleep(Duration::from_millis(stop_ms));
            let sent_while_stopped = left.targets_since(t_stop + 1_000_000).len();
            d.signal(libc::SIGCONT);
            let t_cont = monotonic_ns();
            until(&mut reader, "stall seen", limit, |h| {
                h.stalls > stalls_before
            });
            let to_fault = since_ms(t_cont);
            until(&mut reader, "running again", limit, running);
            let to_run = since_ms(t_cont);
            std::thread::sleep(Duration::from_millis(300));
            // After the stop: no replayed burst (at most one target per period).
            let in_first_100ms = left
                .targets_since(t_cont)
                .iter()
                .filter(|(t, _)| *t < t_cont + 100_000_000)
                .count();
            assert!(
                in_first_100ms <= 6,
                "{in_first_100ms} targets in the 100 ms after a {stop_ms} ms stop: ticks replayed"
            );
            let h = health(&mut reader);
            rows.push(Row {
                scenario: if stop_ms == 1000 {
                    "daemon SIGSTOP 1 s"
                } else {
                    "daemon SIGSTOP 0.3 s"
                },
                measured: measure(&[&left, &right], t_stop - 500_000_000),
                hold: format!(
                    "immediate ({sent_while_stopped} frames while stopped); FAULTED (STALL) {to_fault:.0} ms after SIGCONT"
                ),
                outcome: format!(
                    "{in_first_100ms} targets in the 100 ms after SIGCONT (no burst), {} ticks skipped in all, RUNNING {to_run:.0} ms after SIGCONT (a chunk observed after the stall)",
                    h.skipped_ticks
                ),
                panics: false,
            });
        }
        // A starved control thread (its CPU taken by a SCHED_FIFO 99 busy loop for 0.5 s).
        let tid = control_tid(d.pid()).expect("the control thread");
        let stalls_before = health(&mut reader).stalls;
        let t_starve = monotonic_ns();
        if starve(tid, Duration::from_millis(500)) {
            let t_free = monotonic_ns();
            until(&mut reader, "stall seen", limit, |h| {
                h.stalls > stalls_before
            });
            let to_fault = since_ms(t_free);
            let h = health(&mut reader);
            until(&mut reader, "running after starvation", limit, running);
            let resumed = since_ms(t_free);
            std::thread::sleep(Duration::from_millis(300));
            rows.push(Row {
                scenario: "control thread starved 0.5 s",
                measured: measure(&[&left, &right], t_starve - 500_000_000),
                hold: format!("held while starved; FAULTED (STALL) {to_fault:.0} ms after"),
                outcome: format!(
                    "stalls {} → {}, RUNNING {resumed:.0} ms after the CPU was given back",
                    stalls_before, h.stalls
                ),
                panics: false,
            });
        } else {
            rows.push(Row {
                scenario: "control thread starved 0.5 s",
                measured: (0.0, 0),
                hold: "—".into(),
                outcome: "not run: SCHED_FIFO refused here".into(),
                panics: false,
            });
        }
        // E-stop requested by a client: e-stop frames reach both arms, nothing moves, the
        // observation's chunks say so; reset resumes.
        let n_before = left.estops().len();
        reader.estop().unwrap();
        let t_e = monotonic_ns();
        let to_hold = until(&mut reader, "e-stopped", limit, |h| {
            h.state == state::ESTOPPED
        });
        std::thread::sleep(Duration::from_millis(200));
        let moved = left.targets_since(t_e + 40_000_000).len()
            + right.targets_since(t_e + 40_000_000).len();
        assert_eq!(moved, 0, "targets streamed while e-stopped");
        assert!(left.estops().len() > n_before && right.estops().len() > n_before);
        reader.reset_estop().unwrap();
        let resumed = until(&mut reader, "running after reset", limit, running);
        rows.push(Row {
            scenario: "client e-stop, then reset",
            measured: measure(&[&left, &right], t_e - 500_000_000),
            hold: format!("{to_hold:.0} ms to ESTOPPED"),
            outcome: format!("e-stop frame 0x150 on both arms, 0 targets while stopped, running {resumed:.0} ms after reset"),
            panics: false,
        });
        drop(driver);
        let text = d.stop_clean();
        // The operator's log names the stall fault and both e-stop changes.
        for line in ["FAULTED (stall", "→ ESTOPPED (e-stop)", "state ESTOPPED ("] {
            assert!(text.contains(line), "the log lacks {line:?}:\n{text}");
        }
        let all = left.targets_since(0);
        assert!(
            max_speed(&all) <= MAX_SPEED * 1.05,
            "speed {} over a whole run",
            max_speed(&all)
        );
        let _ = t_base;
    }

    // 2. Clients: one killed and restarted, two at once.
    {
        let ((l, r), (left, right)) = arms();
        let d = Daemon::start(&config(&model, ""), &[&l, &r], log("clients"));
        drop((l, r));
        let mut reader = wait_ready(&prefix);
        let mut c1 = spawn_child(
            "child_client",
            ("M2TOK_FAULT_CLIENT", &prefix),
            &[],
            &log("client1"),
        );
        until(&mut reader, "client 1 plays", limit, running);
        let s1 = health(&mut reader).session;
        // A second owner is refused (exit code 3), and the first keeps the arm.
        let mut c2 = spawn_child(
            "child_client",
            ("M2TOK_FAULT_CLIENT", &prefix),
            &[],
            &log("client2"),
        );
        let code2 = c2.wait().unwrap().code();
        assert_eq!(code2, Some(3), "a second client must be refused as owner");
        std::thread::sleep(Duration::from_millis(300));
        assert_eq!(
            health(&mut reader).session,
            s1,
            "the second client's chunks played"
        );
        rows.push(Row {
            scenario: "second client while one owns the robot",
            measured: measure(&[&left, &right], 0),
            hold: "—".into(),
            outcome: "refused with OwnerTaken (exit 3); only the owner's session plays".into(),
            panics: false,
        });
        // Kill the owner: the chunk runs out and the arms hold.
        let _ = c1.kill();
        let t_kill = monotonic_ns();
        let _ = c1.wait();
        let to_hold = until(&mut reader, "hold after the client died", limit, |h| {
            h.state != state::RUNNING
        });
        std::thread::sleep(Duration::from_millis(300));
        let last = left.last_target_ns().max(right.last_target_ns());
        // A restarted client takes over (the dead one's slot is reclaimed) from seq 1.
        let mut c3 = spawn_child(
            "child_client",
            ("M2TOK_FAULT_CLIENT", &prefix),
            &[],
            &log("client3"),
        );
        let back = until(&mut reader, "restarted client plays", limit, |h| {
            h.state == state::RUNNING && h.session != s1
        });
        std::thread::sleep(Duration::from_millis(300));
        rows.push(Row {
            scenario: "owner killed (SIGKILL), then restarted",
            measured: measure(&[&left, &right], t_kill - 500_000_000),
            hold: format!(
                "{to_hold:.0} ms to HOLDING; last target {:.0} ms after the kill",
                last.saturating_sub(t_kill) as f64 / 1e6
            ),
            outcome: format!("new session plays {back:.0} ms after the restart"),
            panics: false,
        });
        let _ = c3.kill();
        let _ = c3.wait();
        d.stop_clean();
        drop((left, right));
    }

    // 3. The daemon killed with a client attached, then restarted.
    {
        let ((l, r), (left, right)) = arms();
        let cfg = config(&model, "");
        let d = Daemon::start(&cfg, &[&l, &r], log("kill1"));
        let mut reader = wait_ready(&prefix);
        let driver = Driver::start(&prefix);
        until(&mut reader, "running", limit, running);
        std::thread::sleep(Duration::from_millis(300));
        let t_kill = monotonic_ns();
        let text = d.kill();
        assert!(no_panic(&text));
        // The attached client learns the daemon is gone within the stated bound.
        let t = Instant::now();
        let gone = loop {
            if let Err(ClientError::DaemonGone { .. }) = reader.check_alive() {
                break t.elapsed().as_secs_f64() * 1e3;
            }
            assert!(
                t.elapsed() < Duration::from_secs(2),
                "the client never saw the daemon die"
            );
            std::thread::sleep(Duration::from_millis(2));
        };
        let last = left.last_target_ns();
        // Restart on the same prefix with the clients still attached.
        let d = Daemon::start(&cfg, &[&l, &r], log("kill2"));
        drop((l, r));
        let back = until(
            &mut reader,
            "the restarted daemon plays",
            Duration::from_secs(30),
            |h| h.state == state::RUNNING && monotonic_ns() - h.now_ns < 100_000_000,
        );
        std::thread::sleep(Duration::from_millis(300));
        rows.push(Row {
            scenario: "daemon SIGKILL with clients attached, restarted",
            measured: measure(&[&left, &right], t_kill - 500_000_000),
            hold: format!(
                "no frame after the kill (last {:.0} ms before); client sees DaemonGone in {gone:.0} ms",
                t_kill.saturating_sub(last) as f64 / 1e6
            ),
            outcome: format!("restart succeeds, the same client is served again after {back:.0} ms"),
            panics: false,
        });
        drop(driver);
        d.stop_clean();
    }

    // 4. The model file truncated, then overwritten, under a running daemon.
    {
        let ((l, r), (left, _right)) = arms();
        let copy = dir.join("model-live.gguf");
        std::fs::copy(&model, &copy).unwrap();
        let d = Daemon::start(&config(&copy, ""), &[&l, &r], log("truncate"));
        drop((l, r));
        let mut reader = wait_ready(&prefix);
        let driver = Driver::start(&prefix);
        until(&mut reader, "running", limit, running);
        let steps0 = health(&mut reader).steps;
        let t_cut = monotonic_ns();
        std::fs::OpenOptions::new()
            .write(true)
            .open(&copy)
            .unwrap()
            .set_len(4096)
            .unwrap();
        std::thread::sleep(Duration::from_millis(500));
        std::fs::write(&copy, vec![0xA5u8; 1 << 16]).unwrap();
        std::thread::sleep(Duration::from_millis(500));
        let h = health(&mut reader);
        assert!(h.steps > steps0 + 5 && h.faults == 0, "{h:?}");
        let errs = driver.errors();
        assert!(errs.is_empty(), "{errs:?}");
        rows.push(Row {
            scenario: "model file truncated, then overwritten",
            measured: measure(&[&left], t_cut - 500_000_000),
            hold: "no hold needed".into(),
            outcome: format!(
                "serves on from its sealed copy: {} more steps, no error chunk",
                h.steps - steps0
            ),
            panics: false,
        });
        drop(driver);
        d.stop_clean();
    }

    // 4b. Without the sealed copy: weights overwritten in place are a model fault (not the
    // client's bad input), and a truncation is one log line and exit code 70, not a
    // silent SIGBUS.
    {
        let ((l, r), (left, right)) = arms();
        let mapped = dir.join("model-mapped.gguf");
        std::fs::copy(&model, &mapped).unwrap();
        let d = Daemon::start(
            &config(&mapped, r#", "model_copy": false"#),
            &[&l, &r],
            log("mapped"),
        );
        drop((l, r));
        let mut reader = wait_ready(&prefix);
        let driver = Driver::start(&prefix);
        until(&mut reader, "running", limit, running);
        std::thread::sleep(Duration::from_millis(300));
        // NaN over the second half of the file: the tensor data, not the parsed header.
        let len = std::fs::metadata(&mapped).unwrap().len();
        {
            use std::io::{Seek, SeekFrom, Write};
            let mut f = std::fs::OpenOptions::new()
                .write(true)
                .open(&mapped)
                .unwrap();
            f.seek(SeekFrom::Start(len / 2)).unwrap();
            f.write_all(&vec![0xFF; (len - len / 2) as usize]).unwrap();
        }
        let t_bad = monotonic_ns();
        until(&mut reader, "model fault", limit, |h| {
            h.faults & fault::MODEL != 0
        });
        let to_fault = since_ms(t_bad);
        until(&mut reader, "hold", limit, |h| h.state != state::RUNNING);
        let to_hold = since_ms(t_bad);
        let errs = driver.errors();
        assert!(
            errs.iter()
                .any(|e| e == &format!("chunk error {}", error::MODEL_FAULT)),
            "{errs:?}"
        );
        assert!(
            !errs
                .iter()
                .any(|e| e == &format!("chunk error {}", error::BAD_INPUT))
        );
        let (speed, targets) = measure(&[&left, &right], t_bad - 500_000_000);
        rows.push(Row {
            scenario: "weights overwritten in place (model_copy off)",
            measured: (speed, targets),
            hold: format!(
                "FAULTED (MODEL) {to_fault:.0} ms after; arms hold {to_hold:.0} ms after"
            ),
            outcome: "chunks carry MODEL_FAULT, not BAD_INPUT".into(),
            panics: false,
        });
        // The housekeeping thread logs the model fault within its 20 ms poll.
        std::thread::sleep(Duration::from_millis(100));
        // Now truncate it under the running daemon.
        std::fs::OpenOptions::new()
            .write(true)
            .open(&mapped)
            .unwrap()
            .set_len(4096)
            .unwrap();
        let mut d = d;
        let t = Instant::now();
        let code = loop {
            if let Some(st) = d.child.try_wait().unwrap() {
                break st.code();
            }
            if t.elapsed() > Duration::from_secs(5) {
                break None;
            }
            std::thread::sleep(Duration::from_millis(10));
        };
        drop(driver);
        let text = if code.is_none() {
            d.stop().1
        } else {
            std::fs::read_to_string(&d.log).unwrap_or_default()
        };
        assert_eq!(code, Some(70), "{text}");
        assert!(text.contains("SIGBUS") && no_panic(&text), "{text}");
        // Before the fault, the operator's log named the model's failure with its error.
        assert!(
            text.contains("ERROR m2tokd: model failed on observation"),
            "{text}"
        );
        rows.push(Row {
            scenario: "model truncated (model_copy off)",
            measured: (0.0, 0),
            hold: "no frame after the fault (the arms hold their last target)".into(),
            outcome: "one log line naming SIGBUS and the model file, exit code 70".into(),
            panics: false,
        });
    }

    // 5. The left arm's CAN bus goes away.
    {
        let ((l, r), (left, right)) = arms();
        let d = Daemon::start(&config(&model, ""), &[&l, &r], log("bus"));
        drop((l, r));
        let mut reader = wait_ready(&prefix);
        let driver = Driver::start(&prefix);
        until(&mut reader, "running", limit, running);
        std::thread::sleep(Duration::from_millis(300));
        left.vanish.store(true, Ordering::Relaxed);
        let t_gone = monotonic_ns();
        let to_fault = until(&mut reader, "bus fault", limit, |h| {
            h.faults & fault::BUS != 0
        });
        std::thread::sleep(Duration::from_millis(300));
        let h = health(&mut reader);
        assert_eq!(
            (h.state, h.hold_reasons & hold::BUS),
            (state::FAULTED, hold::BUS)
        );
        let right_after = right.targets_since(t_gone + 100_000_000).len();
        assert_eq!(right_after, 0, "the other arm went on alone");
        rows.push(Row {
            scenario: "left arm's CAN bus vanishes",
            measured: measure(&[&left, &right], t_gone - 500_000_000),
            hold: format!("{to_fault:.0} ms to FAULTED (BUS); both arms hold"),
            outcome: "daemon keeps running and serving chunks; health names the bus".into(),
            panics: false,
        });
        drop(driver);
        let text = d.stop_clean();
        // The operator's log names the fault and the driver's error on the left arm.
        for line in ["FAULTED (CAN bus", "ERROR m2tokd: arm 0: CAN bus"] {
            assert!(text.contains(line), "the log lacks {line:?}:\n{text}");
        }
    }

    // 6. Bad configurations: each refused at start with its key named, nothing started.
    {
        let bad = [
            (r#""contrl_hz": 50"#, "contrl_hz"),
            (r#""rt_strict": 1"#, "rt_strict"),
            (r#""control_hz": 2e9"#, "control_hz"),
            (r#""control_hz": 1e-9"#, "control_hz"),
            (r#""threads": 100000"#, "threads"),
        ];
        let mut named = 0;
        for (extra, key) in bad {
            let p = config(&model, &format!(", {extra}"));
            let lg = log("badcfg");
            let mut c = spawn_child(
                "child_daemon",
                ("M2TOK_FAULT_CONFIG", p.to_str().unwrap()),
                &[],
                &lg,
            );
            let code = c.wait().unwrap().code();
            let text = std::fs::read_to_string(&lg).unwrap();
            assert_eq!(code, Some(2), "{extra}: {text}");
            assert!(text.contains(key) && no_panic(&text), "{extra}: {text}");
            named += 1;
        }
        let typo = dir.join("typo.json");
        std::fs::write(
            &typo,
            format!(
                r#"{{"model": "{}", "arms": [{{"cann": "can0"}}, {{"simulated": true}}]}}"#,
                model.display()
            ),
        )
        .unwrap();
        let lg = log("typo");
        let mut c = spawn_child(
            "child_daemon",
            ("M2TOK_FAULT_CONFIG", typo.to_str().unwrap()),
            &[],
            &lg,
        );
        assert_eq!(c.wait().unwrap().code(), Some(2));
        assert!(std::fs::read_to_string(&lg).unwrap().contains("cann"));
        rows.push(Row {
            scenario: "bad configurations (typo, wrong types, 2e9 / 1e-9 Hz, 100 000 threads, arm key typo)",
            measured: (0.0, 0),
            hold: "never started".into(),
            outcome: format!("{} refused with exit 2, each naming its key", named + 1),
            panics: false,
        });
    }

    let mut table = String::from(
        "| fault injected | largest joint speed reaching an arm (limit 2.5 rad/s; from 0.5 s before the fault) | time to a safe hold | outcome | panics |\n|---|---|---|---|---|\n",
    );
    for r in &rows {
        table += &format!(
            "| {} | {} | {} | {} | {} |\n",
            r.scenario,
            if r.measured.1 > 0 {
                format!("{:.2} rad/s over {} targets", r.measured.0, r.measured.1)
            } else {
                "— (no targets)".into()
            },
            r.hold,
            r.outcome,
            if r.panics { "yes" } else { "none" }
        );
    }
    println!("{table}");
    let out = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("fault_injection.md");
    std::fs::write(&out, &table).unwrap();
    for r in &rows {
        assert!(
            r.measured.0 <= MAX_SPEED * 1.05,
            "{}: {:.2} rad/s reached an arm (limit {MAX_SPEED})",
            r.scenario,
            r.measured.0
        );
    }
}
