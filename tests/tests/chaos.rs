//! Chaos: a real master and 4–8 real workers while a script SIGKILLs random workers and starts them again
//! 50+ times and SIGKILLs the master twice, resuming it each time. What must hold at the end: the
//! deadline (outputs within 1 % of it), the accounting (no pixel above the passes handed out, the spp
//! sum equal to `samples_accepted`), and valid outputs for every frame.
//!
//! CI runs a small one. A longer one by hand, e.g.:
//!
//! ```sh
//! GRIDLIGHT_CHAOS="workers=8 deadline=300 kills=600 master_kills=6 width=160 height=120 frames=24" \
//!   cargo test --release -p gridlight-tests --test chaos -- --nocapture
//! ```
//!
//! The kill schedule comes from a seed (`seed=N`, printed), so a failure can be replayed.

use std::path::Path;
use std::process::Child;
use std::time::{Duration, Instant};

use gridlight_tests::{check_counts, free_port, serve_command, worker_command};

struct Settings {
    workers: usize,
    deadline_s: f64,
    kills: usize,
    master_kills: usize,
    width: u32,
    height: u32,
    frames: u32,
    seed: u64,
}

impl Settings {
    fn from_env() -> Settings {
        let mut s = Settings {
            workers: 4,
            deadline_s: 40.0,
            kills: 50,
            master_kills: 2,
            width: 32,
            height: 24,
            frames: 12,
            seed: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .unwrap()
                .as_nanos() as u64,
        };
        for kv in std::env::var("GRIDLIGHT_CHAOS")
            .unwrap_or_default()
            .split_whitespace()
        {
            let (k, v) = kv
                .split_once('=')
                .unwrap_or_else(|| panic!("GRIDLIGHT_CHAOS: {kv} is not key=value"));
            let n = |v: &str| -> f64 {
                v.parse()
                    .unwrap_or_else(|_| panic!("GRIDLIGHT_CHAOS: {k}={v} is not a number"))
            };
            match k {
                "workers" => s.workers = n(v) as usize,
                "deadline" => s.deadline_s = n(v),
                "kills" => s.kills = n(v) as usize,
                "master_kills" => s.master_kills = n(v) as usize,
                "width" => s.width = n(v) as u32,
                "height" => s.height = n(v) as u32,
                "frames" => s.frames = n(v) as u32,
                "seed" => {
                    s.seed = v
                        .parse()
                        .unwrap_or_else(|_| panic!("GRIDLIGHT_CHAOS: seed={v} is not a u64"))
                }
                _ => panic!("GRIDLIGHT_CHAOS: unknown key {k}"),
            }
        }
        assert!(s.workers >= 1 && s.deadline_s >= 10.0);
        s
    }
}

/// splitmix64: the schedule's random numbers (the test needs reproducibility, not quality).
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }

    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

fn serve(s: &Settings, port: u16, token: &Path, out: &Path, resume: bool, log: &Path) -> Child {
    let run: Vec<String> = if resume {
        vec!["--resume".into()]
    } else {
        [
            format!("--frames=0..{}", s.frames),
            format!("--width={}", s.width),
            format!("--height={}", s.height),
            format!("--deadline={}s", s.deadline_s),
        ]
        .into()
    };
    let listen = format!("--listen=127.0.0.1:{port}");
    let args: Vec<&str> = run
        .iter()
        .map(String::as_str)
        .chain([listen.as_str()])
        .collect();
    serve_command(token, out, &args)
        .stderr(
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(log)
                .unwrap(),
        )
        .spawn()
        .unwrap()
}

fn worker(port: u16, token: &Path, dir: &Path, i: usize) -> Child {
    worker_command(
        &format!("http://127.0.0.1:{port}"),
        token,
        &dir.join("cache"),
    )
    .args(["--name", &format!("chaos-{i}")])
    .stderr(
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(dir.join(format!("worker-{i}.log")))
            .unwrap(),
    )
    .spawn()
    .unwrap()
}

fn kill(c: &mut Child) {
    let _ = c.kill(); // SIGKILL
    let _ = c.wait();
}

#[test]
fn random_kills_of_workers_and_master_keep_the_deadline_and_the_accounting() {
    let s = Settings::from_env();
    eprintln!(
        "chaos: {} workers, deadline {} s, {} worker kills, {} master kills, {}x{}x{}, seed={}",
        s.workers, s.deadline_s, s.kills, s.master_kills, s.width, s.height, s.frames, s.seed
    );
    let mut rng = Rng(s.seed);
    let tmp = tempfile::tempdir().unwrap();
    let token = tmp.path().join("token");
    std::fs::write(&token, "chaos-secret-token-0123456789\n").unwrap();
    let out = tmp.path().join("out");
    let master_log = tmp.path().join("master.log");
    let port = free_port();
    let started = Instant::now();
    let mut master = serve(&s, port, &token, &out, false, &master_log);
    let mut workers: Vec<Child> = (0..s.workers)
        .map(|i| worker(port, &token, tmp.path(), i))
        .collect();

    // The schedule: worker kills spread over the first 85 % of the deadline at random times, the
    // master's at random times in the middle of the run (each resumed 0.2–0.7 s later).
    let span = s.deadline_s * 0.85;
    let mut events: Vec<(f64, Option<usize>)> = (0..s.kills)
        .map(|_| (rng.unit() * span, Some(rng.below(s.workers))))
        .collect();
    for k in 0..s.master_kills {
        let slot = span / s.master_kills as f64;
        events.push(((k as f64 + 0.25 + 0.5 * rng.unit()) * slot, None));
    }
    events.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (mut worker_kills, mut master_kills) = (0, 0);
    let mut dying: Vec<Child> = Vec::new();
    let mut latest = 0.0f64;
    for (at, what) in events {
        while started.elapsed().as_secs_f64() < at {
            std::thread::sleep(Duration::from_millis(5));
        }
        latest = latest.max(started.elapsed().as_secs_f64() - at);
        dying.retain_mut(|c| c.try_wait().ok().flatten().is_none());
        match what {
            Some(i) => {
                // SIGKILL, not waited for here: a lavapipe worker's address space takes 1–3 s to tear
                // down on a loaded machine, and the schedule must not slip behind the deadline.
                let _ = workers[i].kill();
                let dead = std::mem::replace(&mut workers[i], worker(port, &token, tmp.path(), i));
                dying.push(dead);
                worker_kills += 1;
            }
            None => {
                kill(&mut master);
                master_kills += 1;
                assert!(
                    !out.join("summary.json").exists(),
                    "a killed master left outputs ({:.1} s into the run, seed={}): {}",
                    started.elapsed().as_secs_f64(),
                    s.seed,
                    std::fs::read_to_string(&master_log).unwrap_or_default()
                );
                std::thread::sleep(Duration::from_millis(200 + rng.below(500) as u64));
                master = serve(&s, port, &token, &out, true, &master_log);
            }
        }
    }
    // The last master runs to the deadline and writes the outputs.
    let limit = Duration::from_secs_f64(s.deadline_s + 30.0);
    let st = loop {
        if let Some(st) = master.try_wait().unwrap() {
            break st;
        }
        assert!(started.elapsed() < limit, "the master is still running");
        std::thread::sleep(Duration::from_millis(50));
    };
    let log = std::fs::read_to_string(&master_log).unwrap_or_default();
    assert!(st.success(), "the master failed: {st}\n{log}");
    // Workers leave when the master says the run is over (or has gone).
    for w in &mut workers {
        let t = Instant::now();
        while w.try_wait().unwrap().is_none() && t.elapsed() < Duration::from_secs(20) {
            std::thread::sleep(Duration::from_millis(50));
        }
        kill(w);
    }

    for mut c in dying {
        let _ = c.wait();
    }
    assert!(worker_kills >= s.kills && master_kills == s.master_kills);
    eprintln!("chaos: the schedule ran at most {latest:.2} s late");
    let sum = check_counts(&out);
    check_ledger(&out, &s);
    let overshoot = sum["overshoot_s"].as_f64().unwrap();
    eprintln!(
        "chaos: {worker_kills} worker kills, {master_kills} master kills; mean spp {:.2}, accepted {}, lost {}, overshoot {overshoot:+.3} s",
        sum["mean_spp"].as_f64().unwrap(),
        sum["samples_accepted"],
        sum["samples_lost"]
    );
    assert_eq!(
        sum["deadline_s"].as_f64().unwrap(),
        s.deadline_s,
        "the deadline moved"
    );
    assert!(
        overshoot <= 0.01 * s.deadline_s,
        "outputs {overshoot:.3} s after a {} s deadline (seed={})",
        s.deadline_s,
        s.seed
    );
    assert!(
        sum["samples_accepted"].as_u64().unwrap() > 0,
        "nothing was rendered (seed={})",
        s.seed
    );
    assert!(
        sum["samples_lost"].as_u64().unwrap() > 0,
        "kills mid-job should lose some leased samples (seed={})",
        s.seed
    );
}

/// From the run's work ledger, beside the EXRs ([`gridlight_tests::ledger_accounting`]): across the
/// master's stops every pixel's new work is one unbroken run of sample indices from 0 (each resumed
/// master's walk went on where the stopped one stood), and its spp in the EXRs is that less the work
/// still outstanding when the run ended, never more (nothing counted twice) and less only by what a
/// killed master was writing. So a stop left no hole — the work in flight and the lost work queued were
/// handed out again by the next master. (Before the ledger a resumed master began a fresh pass:
/// measured here, pixels 1024..1049 spp after 1229 passes handed out.)
fn check_ledger(out: &Path, s: &Settings) {
    let l = gridlight_tests::ledger_accounting(out);
    assert!(
        l.reissued > 0,
        "lost work must have been handed out again (seed={})",
        s.seed
    );
    // What a kill may still cost (docs/reliability.md): the results of the one ingestion group whose
    // `Done`s were synced but whose records the dying master had not all written yet — at most
    // GROUP results a stop.
    let group = gridlight_master::store::INGEST_GROUP as u64;
    assert!(
        l.short() <= s.master_kills as u64 * group * l.largest_job,
        "{} samples handed out, not outstanding and not in the records: holes the stops left (seed={})",
        l.short(),
        s.seed
    );
    eprintln!(
        "chaos: the ledger: {} records, {} re-issues, {} samples outstanding at the end, {} lost to the kills mid-write; spp {}..{}",
        l.records,
        l.reissued,
        l.outstanding.iter().sum::<u64>(),
        l.short(),
        l.spp.iter().min().unwrap(),
        l.spp.iter().max().unwrap(),
    );
}
