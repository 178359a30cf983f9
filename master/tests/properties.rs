//! Property tests over what the network and the disk hand the master: result payloads, sequences of
//! worker calls in any order, and damaged store files. Each runs a bounded number of cases in CI; the
//! same properties are cargo-fuzz targets in `fuzz/` for open-ended runs.
//!
//! What must hold: no panic, no bad sample accepted (non-finite, negative, above the job's spp,
//! radiance without samples), no result accepted for a job that is not that worker's outstanding
//! lease, and a damaged store never opened as anything but the run it was.

use std::collections::{HashMap, HashSet};

use gridlight_master::clock::VirtualClock;
use gridlight_master::control::coord::{
    Coordinator, Counters, Decision, Refusal, Timing, Verdict, check_payload,
};
use gridlight_master::fault::{FaultInjector, FaultModel};
use gridlight_master::keys::Method;
use gridlight_master::sched::JobSizing;
use gridlight_master::store::{Counts, RunKeys, RunState, Store};
use gridlight_master::volume::Volume;
use proptest::prelude::*;

/// Sums for `n` pixels: mostly well-formed values, with a chance of NaN, ±∞, negatives and −0.
fn sums(n: usize) -> impl Strategy<Value = Vec<u8>> {
    prop::collection::vec(
        prop_oneof![
            8 => 0.0f32..100.0,
            1 => Just(f32::NAN),
            1 => Just(f32::INFINITY),
            1 => Just(f32::NEG_INFINITY),
            1 => -100.0f32..-1e-6,
            1 => Just(-0.0f32),
            1 => any::<u32>().prop_map(f32::from_bits),
        ],
        n * 3,
    )
    .prop_map(|v| v.iter().flat_map(|f| f.to_le_bytes()).collect())
}

fn payload() -> impl Strategy<Value = (usize, u32, Vec<u8>, Vec<u8>)> {
    (0usize..48, 0u32..6).prop_flat_map(|(n, spp)| {
        let counts = prop_oneof![
            Just(Vec::new()),
            prop::collection::vec(0u32..spp + 3, n)
                .prop_map(|v| v.iter().flat_map(|c| c.to_le_bytes()).collect()),
            prop::collection::vec(any::<u8>(), 0..n * 4 + 8),
        ];
        let sums = prop_oneof![
            8 => sums(n),
            1 => prop::collection::vec(any::<u8>(), 0..n * 12 + 16),
        ];
        (Just(n), Just(spp), sums, counts)
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    /// The payload check accepts exactly the well-formed results.
    #[test]
    fn result_payloads_are_accepted_only_when_every_value_is_good(
        (n, spp, sums, counts) in payload(),
        nonfinite in 0u64..3,
    ) {
        let r = check_payload(7, n, spp, &sums, &counts, nonfinite);
        let f = |i: usize| -> [f32; 3] {
            let c = &sums[i * 12..i * 12 + 12];
            [0, 4, 8].map(|k| f32::from_le_bytes(c[k..k + 4].try_into().unwrap()))
        };
        let good_len = sums.len() == n * 12 && (counts.is_empty() || counts.len() == n * 4);
        let per_pixel: Option<Vec<u32>> = (!counts.is_empty() && counts.len() == n * 4).then(|| {
            counts.chunks_exact(4).map(|c| u32::from_le_bytes(c.try_into().unwrap())).collect()
        });
        // Samples missing from per-pixel counts must be exactly those the worker reports dropped.
        let shortfall: u64 = per_pixel
            .as_ref()
            .map_or(0, |c| c.iter().map(|&k| spp.saturating_sub(k) as u64).sum());
        let good_values = good_len
            && (0..n).all(|i| f(i).iter().all(|v| v.is_finite() && *v >= 0.0))
            && per_pixel.as_ref().is_none_or(|c| {
                c.iter().enumerate().all(|(i, &k)| k <= spp && (k > 0 || f(i).iter().all(|v| *v == 0.0)))
            })
            && shortfall == nonfinite;
        match r {
            Ok(c) => {
                prop_assert!(good_values, "accepted a bad payload");
                match c {
                    Counts::Each(k) => prop_assert_eq!(k, spp),
                    Counts::PerPixel(v) => prop_assert_eq!(Some(v), per_pixel),
                }
            }
            Err(Refusal::Malformed { job: 7, .. }) => {
                prop_assert!(!good_values, "refused a good payload");
            }
            Err(e) => prop_assert!(false, "unexpected refusal {e}"),
        }
    }
}

#[derive(Clone, Debug)]
enum Op {
    Register,
    GetJob {
        worker: usize,
    },
    /// Submit for one of the issued jobs (by position), as worker `worker`, well-formed or not.
    Submit {
        worker: Option<usize>,
        job: usize,
        good: bool,
    },
    SubmitUnknown {
        worker: usize,
        job_id: u64,
    },
    StaleSession {
        worker: usize,
    },
    Leave {
        worker: usize,
    },
    Advance {
        seconds: f64,
    },
    Reap,
}

fn op() -> impl Strategy<Value = Op> {
    prop_oneof![
        1 => Just(Op::Register),
        4 => (0usize..4).prop_map(|worker| Op::GetJob { worker }),
        6 => (prop::option::weighted(0.3, 0usize..4), 0usize..32, prop::bool::weighted(0.8))
            .prop_map(|(worker, job, good)| Op::Submit { worker, job, good }),
        1 => (0usize..4, any::<u64>()).prop_map(|(worker, job_id)| Op::SubmitUnknown { worker, job_id }),
        1 => (0usize..4).prop_map(|worker| Op::StaleSession { worker }),
        1 => (0usize..4).prop_map(|worker| Op::Leave { worker }),
        2 => (0.0f64..3.0).prop_map(|seconds| Op::Advance { seconds }),
        1 => Just(Op::Reap),
    ]
}

const SESSION: u64 = 0xabc;

fn coordinator(clock: &VirtualClock, method: Method, faults: FaultModel) -> Coordinator {
    let volume = Volume::new(16, 8, 3).unwrap();
    let sizing = JobSizing {
        min_pixels: 8,
        max_pixels: 64,
        ..JobSizing::default()
    };
    let sched = gridlight_master::sched::scheduler(method, volume, 1, 20.0, sizing, None);
    Coordinator::new(
        SESSION,
        sched,
        Box::new(clock.clone()),
        20.0,
        20.0,
        FaultInjector::new(faults, 1),
        Timing::default(),
        16 * 8,
        vec![0; 3],
        Counters::default(),
    )
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(300))]

    /// Any sequence of worker calls: a result is taken only for the caller's own outstanding,
    /// unexpired lease, once; the samples counted equal those of the results taken; nothing panics.
    #[test]
    fn results_are_taken_only_for_the_callers_own_outstanding_lease(
        ops in prop::collection::vec(op(), 1..120),
        etpf in any::<bool>(),
        rf in any::<bool>(),
    ) {
        let clock = VirtualClock::new();
        let method = if etpf { Method::Etpf } else { Method::Mqs };
        let faults = if rf { FaultModel::Random { p: 0.5 } } else { FaultModel::None };
        let mut c = coordinator(&clock, method, faults);
        let mut workers: Vec<u64> = Vec::new();
        // Issued jobs: id → (worker, pixels, spp, lease end).
        let mut issued: Vec<(u64, u64, usize, u32, f64)> = Vec::new();
        let mut answered: HashSet<u64> = HashSet::new();
        let mut left: HashSet<u64> = HashSet::new();
        let mut taken_samples = 0u64;
        let mut taken_jobs = 0u64;
        let mut per_worker_jobs: HashMap<u64, usize> = HashMap::new();
        let mut now = 0.0;
        for op in ops {
            match op {
                Op::Register => workers.push(c.register(format!("w{}", workers.len()), "test".into(), "software".into())),
                Op::GetJob { worker } => {
                    let Some(&w) = workers.get(worker) else { continue };
                    // Otherwise stop, retry, or refused (left, dropped as silent): nothing issued.
                    if let Ok((Decision::Job { job, lease_ms }, _)) = c.get_job(SESSION, w) {
                        prop_assert_eq!(job.worker, w);
                        prop_assert!(!left.contains(&w), "a job for a worker that left");
                        *per_worker_jobs.entry(w).or_default() += 1;
                        issued.push((job.id, w, job.pixels.len(), job.spp, now + lease_ms as f64 / 1000.0));
                    }
                }
                Op::Submit { worker, job, good } => {
                    let Some(&(id, owner, n, spp, _until)) = issued.get(job) else { continue };
                    let w = match worker {
                        None => owner,
                        Some(i) => match workers.get(i) {
                            Some(&w) => w,
                            None => continue,
                        },
                    };
                    let sums = if good { vec![0u8; n * 12] } else { f32::NAN.to_le_bytes().repeat(n * 3) };
                    let pre = c.precheck(SESSION, w, id);
                    let payload = pre.as_ref().ok().map(|&(pn, pspp)| {
                        prop_assert_eq!((pn, pspp), (n, spp));
                        Ok(check_payload(id, pn, pspp, &sums, &[], 0))
                    });
                    let payload = match payload {
                        Some(Ok(p)) => Some(p),
                        Some(Err(e)) => return Err(e),
                        None => None,
                    };
                    match (pre, payload) {
                        (Ok(_), Some(Ok(counts))) => {
                            prop_assert!(good, "a NaN payload passed the check");
                            let v = c.commit(SESSION, w, id, bytes::Bytes::from(sums), counts, 0.0);
                            match v {
                                Ok(verdict) => {
                                    prop_assert_eq!(owner, w, "took a result from a worker that does not hold the lease");
                                    prop_assert!(answered.insert(id), "took job {} twice", id);
                                    if let Verdict::Accepted(b) = verdict {
                                        prop_assert_eq!(b.pixels.len(), n);
                                        taken_samples += n as u64 * spp as u64;
                                        taken_jobs += 1;
                                    }
                                }
                                Err(e) => prop_assert!(false, "commit refused after precheck: {}", e),
                            }
                        }
                        (Ok(_), Some(Err(_))) => prop_assert!(!good),
                        (Ok(_), None) => unreachable!(),
                        (Err(e), _) => {
                            // Refused: not the owner, already answered, expired/lost, unknown worker or over.
                            let fine = owner != w
                                || answered.contains(&id)
                                || matches!(e, Refusal::LeaseExpired(_) | Refusal::RunOver | Refusal::UnknownWorker(_) | Refusal::UnknownJob(_));
                            prop_assert!(fine, "refused a valid result: {}", e);
                        }
                    }
                }
                Op::SubmitUnknown { worker, job_id } => {
                    let Some(&w) = workers.get(worker) else { continue };
                    if issued.iter().any(|j| j.0 == job_id) { continue }
                    prop_assert!(c.precheck(SESSION, w, job_id).is_err());
                }
                Op::StaleSession { worker } => {
                    let Some(&w) = workers.get(worker) else { continue };
                    let stale = matches!(c.get_job(SESSION + 1, w), Err(Refusal::Session { .. }));
                    prop_assert!(stale, "a stale session was served");
                    if let Some(&(id, ..)) = issued.iter().find(|j| j.1 == w) {
                        let stale = matches!(c.precheck(SESSION + 1, w, id), Err(Refusal::Session { .. }));
                        prop_assert!(stale, "a stale session's result was checked");
                    }
                }
                Op::Leave { worker } => {
                    let Some(&w) = workers.get(worker) else { continue };
                    if c.leave(SESSION, w).is_ok() {
                        left.insert(w);
                    }
                }
                Op::Advance { seconds } => {
                    now += seconds;
                    clock.advance_to(now);
                }
                Op::Reap => {
                    let _ = c.reap();
                }
            }
            let k = c.counters();
            prop_assert!(k.samples_accepted <= taken_samples, "accepted {} > taken {}", k.samples_accepted, taken_samples);
        }
        let k = c.counters();
        prop_assert_eq!(k.samples_accepted, taken_samples);
        // Jobs are counted once each: every answered one accepted or rejected, the rest lost or out.
        prop_assert_eq!(k.jobs_accepted, taken_jobs);
        prop_assert_eq!(k.jobs_accepted + k.jobs_rejected, answered.len() as u64);
        prop_assert!(k.jobs_accepted + k.jobs_rejected + k.jobs_lost <= issued.len() as u64);
        prop_assert_eq!(c.frame_mean_spp().iter().sum::<f64>() * 16.0 * 8.0, taken_samples as f64);
    }
}

fn keys() -> RunKeys {
    RunKeys {
        width: 8,
        height: 4,
        frames: 2,
        first_frame: 0,
        layout: "frame-major".into(),
        scene_hash: 0x5eed,
        method: Method::Mqs,
        faults: FaultModel::None,
        seed: 3,
        spp_per_pass: 1,
        scene: Default::default(),
        reconstruction: Default::default(),
        lost_work: Default::default(),
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(400))]

    /// A store file with damaged header bytes, or cut short, or grown: opened as the same run or
    /// refused with a reason — never a panic, never other keys.
    #[test]
    fn damaged_store_headers_are_refused_or_read_as_they_were(
        flips in prop::collection::vec((0usize..40 * 1024, any::<u8>()), 0..6),
        resize in prop_oneof![Just(None), (0usize..80 * 1024).prop_map(Some)],
    ) {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("run.store");
        let s = Store::create(&p, keys(), RunState::default()).unwrap();
        s.close().unwrap();
        let mut bytes = std::fs::read(&p).unwrap();
        let original_len = bytes.len();
        for &(at, x) in &flips {
            if at < bytes.len() {
                bytes[at] ^= x | 1;
            }
        }
        if let Some(len) = resize {
            bytes.resize(len, 0);
        }
        std::fs::write(&p, &bytes).unwrap();
        match Store::open(&p) {
            Ok(s) => {
                prop_assert_eq!(s.keys(), &keys());
                prop_assert_eq!(bytes.len(), original_len);
            }
            Err(e) => prop_assert!(!e.to_string().is_empty()),
        }
    }

    /// Arbitrary bytes are never a store.
    #[test]
    fn arbitrary_files_are_not_stores(bytes in prop::collection::vec(any::<u8>(), 0..70_000)) {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.store");
        std::fs::write(&p, &bytes).unwrap();
        prop_assert!(Store::open(&p).is_err());
    }
}
