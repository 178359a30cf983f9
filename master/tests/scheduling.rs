//! Schedulers driven by a deterministic virtual grid (synthetic results of radiance 1): MQS keeps every
//! pixel of every frame within one pass of every other under NF; ETPF's samples follow its slices; no job
//! outlives the deadline; faults thin the results as modelled.

use gridlight_master::fault::{FaultInjector, FaultModel};
use gridlight_master::job::Outcome;
use gridlight_master::keys::Method;
use gridlight_master::sched::{JobSizing, Scheduler, scheduler};
use gridlight_master::volume::Volume;

struct Run {
    /// spp per pixel (frame-major).
    spp: Vec<u32>,
    accepted: u64,
    rejected: u64,
    last_arrival: f64,
    passes: u64,
}

/// Workers of the given speeds (samples/s) ask for jobs whenever free; results arrive after
/// samples / speed seconds of virtual time and are accepted unless the fault model rejects them.
fn simulate(
    method: Method,
    volume: &Volume,
    deadline: f64,
    speeds: &[f64],
    faults: FaultModel,
) -> Run {
    let sizing = JobSizing {
        target_seconds: deadline / 50.0,
        min_pixels: 16,
        initial_rate: speeds[0],
        ..JobSizing::default()
    };
    simulate_with(method, volume, deadline, speeds, faults, sizing, |_, _| {})
}

/// [`simulate`] with the caller's sizing; `job` sees every job as it is issued, with its worker, and
/// workers report their render time as real ones do (so fast ones may get deep jobs).
fn simulate_with(
    method: Method,
    volume: &Volume,
    deadline: f64,
    speeds: &[f64],
    faults: FaultModel,
    sizing: JobSizing,
    mut job_seen: impl FnMut(usize, &gridlight_master::job::Job),
) -> Run {
    let mut s: Box<dyn Scheduler> = scheduler(method, volume.clone(), 1, deadline, sizing, None);
    let mut inject = FaultInjector::new(faults, 99);
    let mut free_at: Vec<f64> = vec![0.0; speeds.len()];
    let mut run = Run {
        spp: vec![0; volume.len() as usize],
        accepted: 0,
        rejected: 0,
        last_arrival: 0.0,
        passes: 0,
    };
    let mut idle = vec![false; speeds.len()];
    loop {
        // The worker that is free first asks next (ties: lowest id) — a discrete-event loop.
        let Some(w) = (0..speeds.len())
            .filter(|&w| !idle[w])
            .min_by(|&a, &b| free_at[a].total_cmp(&free_at[b]).then(a.cmp(&b)))
        else {
            break;
        };
        let now = free_at[w];
        let Some(job) = s.next_job(w as u64, now) else {
            match s.retry_at(now) {
                Some(t) => free_at[w] = t,
                None => idle[w] = true,
            }
            continue;
        };
        job_seen(w, &job);
        let done = now + job.samples() as f64 / speeds[w];
        free_at[w] = done;
        s.observe_render(w as u64, job.samples(), job.samples() as f64 / speeds[w]);
        run.last_arrival = run.last_arrival.max(done);
        let outcome = if done > deadline {
            Outcome::Rejected { at: done }
        } else if inject.reject(done, deadline) {
            run.rejected += job.samples();
            Outcome::Rejected { at: done }
        } else {
            for &p in &job.pixels {
                run.spp[p as usize] += job.spp;
            }
            run.accepted += job.samples();
            Outcome::Accepted { at: done }
        };
        s.on_outcome(&job, outcome);
    }
    run.passes = s.passes();
    run
}

fn frame_mean_spp(v: &Volume, spp: &[u32]) -> Vec<f64> {
    let n = (v.width * v.height) as usize;
    spp.chunks(n)
        .map(|c| c.iter().map(|&x| x as f64).sum::<f64>() / n as f64)
        .collect()
}

#[test]
fn mqs_spp_is_flat_across_the_volume_under_nf() {
    let v = Volume::new(40, 30, 12).unwrap();
    let run = simulate(Method::Mqs, &v, 60.0, &[2000.0, 2000.0], FaultModel::None);
    let (lo, hi) = (
        *run.spp.iter().min().unwrap(),
        *run.spp.iter().max().unwrap(),
    );
    assert!(
        hi - lo <= 1,
        "every pixel within one pass of every other: spp {lo}..{hi}"
    );
    assert!(lo >= 10, "the run did real work: min spp {lo}");
    assert!(
        run.last_arrival <= 60.0,
        "no result after the deadline ({})",
        run.last_arrival
    );
    assert_eq!(run.accepted, run.spp.iter().map(|&s| s as u64).sum::<u64>());
}

#[test]
fn etpf_samples_follow_the_slices() {
    let v = Volume::new(40, 30, 12).unwrap();
    // Equal slices and equal cost: every frame gets about the same spp, all of it inside its slice.
    let run = simulate(Method::Etpf, &v, 60.0, &[2000.0, 2000.0], FaultModel::None);
    let means = frame_mean_spp(&v, &run.spp);
    let avg = means.iter().sum::<f64>() / means.len() as f64;
    for (f, m) in means.iter().enumerate() {
        assert!(
            (m - avg).abs() <= 0.15 * avg,
            "frame {f}: {m} spp vs average {avg}"
        );
    }
    // Within a frame, passes are complete or one short.
    let n = (v.width * v.height) as usize;
    for (f, frame) in run.spp.chunks(n).enumerate() {
        let (lo, hi) = (frame.iter().min().unwrap(), frame.iter().max().unwrap());
        assert!(hi - lo <= 1, "frame {f}: spp {lo}..{hi}");
    }
}

#[test]
fn etpf_each_frame_gets_exactly_its_slice() {
    // One worker: each frame gets what its own slice produced — samples/s × slice length — and no more.
    let v = Volume::new(16, 16, 4).unwrap();
    let run = simulate(Method::Etpf, &v, 40.0, &[1000.0], FaultModel::None);
    let means = frame_mean_spp(&v, &run.spp);
    let expected = 1000.0 * 10.0 / 256.0; // samples/s × slice / pixels
    for m in &means {
        assert!(
            (m - expected).abs() < 0.2 * expected,
            "{means:?} vs {expected}"
        );
    }
}

#[test]
fn jobs_never_outlive_the_deadline_even_with_slow_workers() {
    let v = Volume::new(64, 64, 8).unwrap();
    for method in [Method::Mqs, Method::Etpf] {
        let run = simulate(method, &v, 10.0, &[5000.0, 50.0, 500.0], FaultModel::None);
        assert!(
            run.last_arrival <= 10.0,
            "{method:?}: last result at {}",
            run.last_arrival
        );
    }
}

#[test]
fn rf50_halves_the_accepted_samples_and_stays_even() {
    let v = Volume::new(40, 30, 12).unwrap();
    let nf = simulate(Method::Mqs, &v, 60.0, &[2000.0, 2000.0], FaultModel::None);
    let rf = simulate(
        Method::Mqs,
        &v,
        60.0,
        &[2000.0, 2000.0],
        FaultModel::Random { p: 0.5 },
    );
    let frac = rf.accepted as f64 / (rf.accepted + rf.rejected) as f64;
    assert!((frac - 0.5).abs() < 0.1, "accepted fraction {frac}");
    assert!(rf.accepted < nf.accepted);
    // MQS spreads the loss over all frames: per-frame means stay within 10 % of each other.
    let means = frame_mean_spp(&v, &rf.spp);
    let avg = means.iter().sum::<f64>() / means.len() as f64;
    assert!(
        means.iter().all(|m| (m - avg).abs() < 0.1 * avg),
        "{means:?}"
    );
}

#[test]
fn faster_workers_get_larger_jobs() {
    use gridlight_master::sched::Mqs;
    let v = Volume::new(64, 64, 8).unwrap();
    let mut s = Mqs::new(
        v,
        1,
        100.0,
        JobSizing {
            initial_rate: 1000.0,
            min_pixels: 1,
            ..JobSizing::default()
        },
        None,
    );
    let a = s.next_job(1, 0.0).unwrap();
    s.on_outcome(
        &a,
        Outcome::Accepted {
            at: a.samples() as f64 / 10_000.0,
        },
    );
    let b = s.next_job(2, 0.0).unwrap();
    s.on_outcome(
        &b,
        Outcome::Accepted {
            at: b.samples() as f64 / 100.0,
        },
    );
    let fast = s.next_job(1, 1.0).unwrap();
    let slow = s.next_job(2, 1.0).unwrap();
    assert!(
        fast.pixels.len() >= 20 * slow.pixels.len(),
        "fast {} vs slow {}",
        fast.pixels.len(),
        slow.pixels.len()
    );
}

/// A worker that wants more than the whole volume gets whole passes several times over: each pixel's
/// sample ranges stay contiguous from 0 and never overlap, and the passes count what was handed out.
#[test]
fn volumes_smaller_than_a_job_are_taken_several_passes_at_once() {
    let v = Volume::new(8, 4, 2).unwrap();
    let sizing = JobSizing {
        min_pixels: 4,
        target_seconds: 1.0,
        ..JobSizing::default()
    };
    for method in [Method::Mqs, Method::Etpf] {
        let mut s = scheduler(method, v.clone(), 2, 1000.0, sizing.clone(), None);
        let mut next_sample = vec![0u32; v.len() as usize];
        let mut multi = 0;
        let mut now = 0.0;
        for _ in 0..50 {
            let job = s.next_job(0, now).expect("a job");
            assert_eq!(job.spp % 2, 0, "whole passes of 2 spp");
            multi += (job.spp > 2) as u32;
            for &p in &job.pixels {
                assert_eq!(
                    next_sample[p as usize], job.first_sample,
                    "{method:?}: pixel {p}"
                );
                next_sample[p as usize] += job.spp;
            }
            now += 0.001;
            // Answered at once: the worker looks very fast, so it is offered ever larger jobs.
            s.on_outcome(&job, Outcome::Accepted { at: now });
        }
        assert!(multi > 0, "{method:?}: no job spanned several passes");
        let handed: u64 = next_sample.iter().map(|&n| n as u64).sum();
        assert!(
            handed <= s.passes() * 2 * v.len(),
            "{method:?}: more samples than passes allow"
        );
    }
}

/// However many workers there are, their jobs together stay within `max_outstanding_pixels`, so the
/// master's in-flight memory does not grow with the grid; a lone fast worker still gets its full job.
#[test]
fn outstanding_pixels_are_bounded_however_many_workers_come() {
    use gridlight_master::sched::JobSizer;
    let sizing = JobSizing {
        max_pixels: 65_536,
        ..JobSizing::default()
    };
    let budget = sizing.max_outstanding_pixels;
    let mut sizer = JobSizer::new(sizing);
    sizer.observe(0, 50_000_000, 1.0);
    assert_eq!(sizer.pixels_for(0, 1, 0.0, 1e9), 65_536, "one fast worker");
    for w in 1..256 {
        sizer.observe(w, 50_000_000, 1.0);
    }
    let n = sizer.pixels_for(3, 1, 0.0, 1e9);
    assert!(
        n * 256 <= budget,
        "256 workers × {n} pixels exceed {budget}"
    );
    assert!(
        n >= budget / 256 / 2,
        "jobs shrank more than the budget asks: {n}"
    );
}

/// A fast worker among slow ones gets deep jobs (several passes per pixel per result) while the slow
/// ones keep one pass: every pixel's samples stay one contiguous run of its sequence, no pixel gets a
/// pass twice, and the plane stays flat to within one deep job.
#[test]
fn a_fast_worker_gets_deep_jobs_and_the_plane_stays_flat() {
    let v = Volume::new(40, 30, 12).unwrap();
    let deadline = 60.0;
    let speeds = [20_000.0, 2000.0, 2000.0];
    let sizing = JobSizing {
        target_seconds: deadline / 50.0,
        min_pixels: 16,
        initial_rate: 2000.0,
        // The fast worker renders 8× what its connection should carry in results.
        max_worker_results_per_second: 2500.0,
        ..JobSizing::default()
    };
    let mut next_sample = vec![0u32; v.len() as usize];
    let mut depth_by_worker = [0u32; 3];
    let mut broken = None;
    let run = simulate_with(
        Method::Mqs,
        &v,
        deadline,
        &speeds,
        FaultModel::None,
        sizing,
        |w, job| {
            depth_by_worker[w] = depth_by_worker[w].max(job.spp);
            for &p in &job.pixels {
                if next_sample[p as usize] != job.first_sample && broken.is_none() {
                    broken = Some((p, next_sample[p as usize], job.first_sample, job.spp));
                }
                next_sample[p as usize] = job.first_sample + job.spp;
            }
        },
    );
    assert_eq!(
        broken, None,
        "(pixel, its next sample, job's first sample, job's spp)"
    );
    assert_eq!(
        depth_by_worker[0], 8,
        "the fast worker's jobs: {depth_by_worker:?}"
    );
    assert_eq!(
        &depth_by_worker[1..],
        &[1, 1],
        "the slow ones stay one pass deep"
    );
    let (lo, hi) = (
        *run.spp.iter().min().unwrap(),
        *run.spp.iter().max().unwrap(),
    );
    assert!(lo >= 40, "the run did real work: min spp {lo}");
    assert!(hi - lo <= 8, "flat to within one deep job: spp {lo}..{hi}");
    assert!(
        run.spp.iter().all(|&n| n as u64 <= run.passes),
        "no pixel above the {} passes handed out",
        run.passes
    );
    assert_eq!(run.accepted, run.spp.iter().map(|&s| s as u64).sum::<u64>());
    assert!(run.last_arrival <= deadline, "no result after the deadline");
}

/// Depth comes only from rates the worker reports itself, grows with them, and falls back to one
/// pass when the time left would hold too few sweeps of the volume.
#[test]
fn job_depth_follows_the_reported_render_rate_and_the_time_left() {
    use gridlight_master::sched::JobSizer;
    let mut sizer = JobSizer::new(JobSizing::default());
    let len = 1024 * 768 * 720;
    sizer.observe(0, 100_000_000, 1.0);
    assert_eq!(
        sizer.depth(0, 1, 0.0, 90.0, len),
        1,
        "round trips alone never deepen"
    );
    sizer.observe_render(0, 100_000_000, 1.0);
    // 100 M/s over 4 M results/s a connection: 25 passes; 90 s of 100 M/s is 15.9 sweeps of this
    // volume, and at least 4 must stay: 3.
    assert_eq!(sizer.depth(0, 1, 0.0, 90.0, len), 3);
    assert_eq!(sizer.depth(0, 1, 0.0, 90.0, 320 * 240 * 48), 25);
    assert_eq!(
        sizer.depth(0, 1, 89.9, 90.0, len),
        1,
        "the last sweeps are one pass deep"
    );
    sizer.observe_render(1, 1_000_000, 1.0);
    assert_eq!(
        sizer.depth(1, 1, 0.0, 90.0, 320 * 240 * 48),
        7,
        "the store's share: 101 M / 16 M"
    );
}

/// Under rejections and losses, each pixel's accepted sample indices are a prefix of its sequence apart
/// from work that is waiting to be handed out again: a rejected or lost job's exact work (same pixels,
/// same sample indices) is re-issued before any new work, new work always continues each pixel's
/// sequence where the work handed out so far ends, and nothing is handed out twice while it is
/// outstanding. MQS (with a fast worker's deep jobs too) and ETPF; RF50 plus every fifth job lost.
#[test]
fn lost_and_rejected_work_is_reissued_so_every_pixels_samples_stay_a_prefix() {
    for (method, speeds) in prefix_cases() {
        prefix_run(method, &speeds, &[]);
    }
}

/// The same across stops of the master: at each stop the scheduler is dropped with a job in flight
/// and lost work queued, and a new one takes up the work ledger ([`Replayed`]) and the header's
/// pass (its job ids from the ledger alone). The resumed scheduler hands out exactly the work the stop
/// cut off, first, and its walks continue where they stood — so the prefix property holds across
/// the stops (before the ledger, the interrupted pass's rest and the work in flight became holes).
#[test]
fn a_resumed_scheduler_hands_out_exactly_what_a_stop_cut_off() {
    for (method, speeds) in prefix_cases() {
        prefix_run(method, &speeds, &[37, 90, 91, 150]);
    }
}

fn prefix_cases() -> [(Method, Vec<f64>); 3] {
    [
        (Method::Mqs, vec![3000.0, 5000.0]),
        (Method::Mqs, vec![3000.0, 400_000.0]),
        (Method::Etpf, vec![3000.0, 5000.0]),
    ]
}

/// One run of [`lost_and_rejected_work_is_reissued_so_every_pixels_samples_stay_a_prefix`], the
/// master stopping right after handing out the jobs numbered in `stops`.
fn prefix_run(method: Method, speeds: &[f64], stops: &[u64]) {
    use gridlight_master::keys::SchedulerState;
    use gridlight_master::ledger::{Entry, RECORD, replay};
    use std::collections::HashMap;
    let v = Volume::new(24, 16, 6).unwrap();
    let deadline = 40.0;
    let sizing = JobSizing {
        target_seconds: deadline / 60.0,
        min_pixels: 8,
        initial_rate: speeds[0],
        ..JobSizing::default()
    };
    let mut s: Box<dyn Scheduler> = scheduler(method, v.clone(), 1, deadline, sizing.clone(), None);
    let mut ledger: Vec<Entry> = Vec::new();
    let mut inject = FaultInjector::new(FaultModel::Random { p: 0.5 }, 7);
    // Per pixel: accepted indices, and how far the work handed out reaches.
    let mut accepted: Vec<Vec<bool>> = vec![Vec::new(); v.len() as usize];
    let mut handed: Vec<u32> = vec![0; v.len() as usize];
    // (pixel, first sample) → spp of work rejected or lost, not yet handed out again.
    let mut waiting: HashMap<(u64, u32), u32> = HashMap::new();
    let (mut reissued, mut lost, mut rejected, mut restored) = (0u64, 0u64, 0u64, 0u64);
    let mut free_at = vec![0.0f64; speeds.len()];
    let mut idle = vec![false; speeds.len()];
    let mut jobs = 0u64;
    while let Some(w) = (0..speeds.len())
        .filter(|&w| !idle[w])
        .min_by(|&a, &b| free_at[a].total_cmp(&free_at[b]).then(a.cmp(&b)))
    {
        let now = free_at[w];
        let Some(job) = s.next_job(w as u64, now) else {
            match s.retry_at(now) {
                Some(t) => free_at[w] = t,
                None => idle[w] = true,
            }
            continue;
        };
        jobs += 1;
        ledger.push(Entry::issue(&job));
        let redo = job
            .pixels
            .iter()
            .all(|&p| waiting.contains_key(&(p, job.first_sample)));
        if redo {
            for &p in &job.pixels {
                // A deep job's lost work may come back to a slower worker cut by samples too.
                let spp = waiting.remove(&(p, job.first_sample)).unwrap();
                assert!(
                    job.spp <= spp,
                    "{method:?}: pixel {p} re-issued beyond its lost work"
                );
                if job.spp < spp {
                    waiting.insert((p, job.first_sample + job.spp), spp - job.spp);
                }
            }
            reissued += job.samples();
        } else {
            assert!(
                waiting.is_empty(),
                "{method:?}: new work (job {jobs}) while {} pixels' lost work waits",
                waiting.len()
            );
            for &p in &job.pixels {
                assert_eq!(
                    job.first_sample, handed[p as usize],
                    "{method:?}: pixel {p}'s new samples do not continue its sequence (job {jobs})"
                );
                handed[p as usize] = job.first_sample + job.spp;
            }
        }
        if stops.contains(&jobs) {
            // The master stops with this job in flight: its work waits, as the queue's does.
            for &p in &job.pixels {
                waiting.insert((p, job.first_sample), job.spp);
            }
            let bytes: Vec<u8> = ledger.iter().flat_map(|e| e.encode()).collect();
            assert_eq!(bytes.len(), ledger.len() * RECORD);
            let replayed = replay(&bytes).unwrap();
            assert_eq!(
                replayed.samples(),
                waiting.values().map(|&n| n as u64).sum::<u64>(),
                "{method:?}: the ledger's outstanding work is what waits"
            );
            let header = SchedulerState {
                next_job_id: 0,
                ..s.state()
            };
            s = scheduler(
                method,
                v.clone(),
                1,
                deadline,
                sizing.clone(),
                Some(&header),
            );
            s.restore(&replayed).unwrap();
            restored += replayed.samples();
            continue;
        }
        let done = now + job.samples() as f64 / speeds[w];
        free_at[w] = done;
        s.observe_render(w as u64, job.samples(), job.samples() as f64 / speeds[w]);
        let outcome = if jobs.is_multiple_of(5) {
            lost += job.samples();
            Outcome::Lost
        } else if done > deadline || inject.reject(done, deadline) {
            rejected += job.samples();
            Outcome::Rejected { at: done }
        } else {
            Outcome::Accepted { at: done }
        };
        if matches!(outcome, Outcome::Accepted { .. }) {
            ledger.push(Entry::Done(job.id));
            for &p in &job.pixels {
                let a = &mut accepted[p as usize];
                let end = (job.first_sample + job.spp) as usize;
                if a.len() < end {
                    a.resize(end, false);
                }
                for (i, seen) in a
                    .iter_mut()
                    .enumerate()
                    .take(end)
                    .skip(job.first_sample as usize)
                {
                    assert!(!*seen, "{method:?}: pixel {p} sample {i} accepted twice");
                    *seen = true;
                }
            }
        } else {
            for &p in &job.pixels {
                waiting.insert((p, job.first_sample), job.spp);
            }
        }
        s.on_outcome(&job, outcome);
    }
    assert!(
        reissued > 0 && lost > 0 && rejected > 0,
        "{method:?}: the run must exercise re-issue"
    );
    assert_eq!(
        restored > 0,
        !stops.is_empty(),
        "{method:?}: the stops must leave work outstanding"
    );
    // Every pixel: indices below what was handed out are accepted, or waiting (the deadline came
    // before they could be handed out again).
    let mut holes = 0u64;
    for p in 0..v.len() {
        let a = &accepted[p as usize];
        for i in 0..handed[p as usize] {
            if !a.get(i as usize).copied().unwrap_or(false) {
                let waits = waiting
                    .iter()
                    .any(|(&(q, first), &spp)| q == p && (first..first + spp).contains(&i));
                assert!(
                    waits,
                    "{method:?}: pixel {p} lacks sample {i}, which is not waiting"
                );
                holes += 1;
            }
        }
    }
    let total: u64 = handed.iter().map(|&h| h as u64).sum();
    assert!(
        (holes as f64) < 0.2 * total as f64,
        "{method:?}: {holes} of {total} samples still missing at the end"
    );
}

/// `--lost-work discard`, the paper's MQS: rejected and lost work is gone. Every job is new work
/// whose pixels continue their sequences where the work handed out ends — so no (pixel, sample
/// index) is ever handed out twice, and the lost indices stay holes; a resumed scheduler hands out
/// nothing of what the stop cut off. The same workload under `reissue` does hand lost work out again
/// (so the check above is the policy's, not the workload's). MQS, deep MQS, ETPF; RF50 plus every
/// fifth job lost, and a stop of the master after job 90.
#[test]
fn discarded_work_is_never_handed_out_again() {
    use gridlight_master::keys::LostWork;
    use gridlight_master::ledger::{Entry, replay};
    for (method, speeds) in prefix_cases() {
        for policy in [LostWork::Discard, LostWork::Reissue] {
            let v = Volume::new(24, 16, 6).unwrap();
            let deadline = 40.0;
            let sizing = JobSizing {
                target_seconds: deadline / 60.0,
                min_pixels: 8,
                initial_rate: speeds[0],
                ..JobSizing::default()
            };
            let new =
                |state: Option<&gridlight_master::keys::SchedulerState>| -> Box<dyn Scheduler> {
                    let mut s = scheduler(method, v.clone(), 1, deadline, sizing.clone(), state);
                    s.use_lost_work(policy);
                    s
                };
            let mut s: Box<dyn Scheduler> = new(None);
            let mut inject = FaultInjector::new(FaultModel::Random { p: 0.5 }, 7);
            let mut handed: Vec<u32> = vec![0; v.len() as usize];
            let mut ledger: Vec<Entry> = Vec::new();
            let (mut free_at, mut idle) = (vec![0.0f64; speeds.len()], vec![false; speeds.len()]);
            let (mut jobs, mut reissued, mut restored) = (0u64, 0u64, 0u64);
            while let Some(w) = (0..speeds.len())
                .filter(|&w| !idle[w])
                .min_by(|&a, &b| free_at[a].total_cmp(&free_at[b]).then(a.cmp(&b)))
            {
                let now = free_at[w];
                let Some(job) = s.next_job(w as u64, now) else {
                    match s.retry_at(now) {
                        Some(t) => free_at[w] = t,
                        None => idle[w] = true,
                    }
                    continue;
                };
                jobs += 1;
                ledger.push(Entry::issue(&job));
                // Work handed out again after the stop has no parent in the new scheduler's eyes.
                let again = job.origin.redo_of.is_some()
                    || job
                        .pixels
                        .iter()
                        .enumerate()
                        .any(|(k, &p)| job.first_of(k) < handed[p as usize]);
                if again {
                    reissued += 1;
                } else {
                    for (k, &p) in job.pixels.iter().enumerate() {
                        assert_eq!(
                            job.first_of(k),
                            handed[p as usize],
                            "{method:?} {policy:?}: pixel {p} skipped sample indices (job {jobs})"
                        );
                        handed[p as usize] = job.first_of(k) + job.spp;
                    }
                }
                if jobs == 90 {
                    // A stop with this job in flight.
                    let bytes: Vec<u8> = ledger.iter().flat_map(|e| e.encode()).collect();
                    let replayed = replay(&bytes).unwrap();
                    assert!(replayed.samples() >= job.samples(), "{method:?}");
                    restored += replayed.samples();
                    s = new(Some(&s.state()));
                    s.restore(&replayed).unwrap();
                    continue;
                }
                let done = now + job.samples() as f64 / speeds[w];
                free_at[w] = done;
                s.observe_render(w as u64, job.samples(), job.samples() as f64 / speeds[w]);
                let outcome = if jobs.is_multiple_of(5) {
                    Outcome::Lost
                } else if done > deadline || inject.reject(done, deadline) {
                    Outcome::Rejected { at: done }
                } else {
                    ledger.push(Entry::Done(job.id));
                    Outcome::Accepted { at: done }
                };
                s.on_outcome(&job, outcome);
            }
            assert!(restored > 0, "{method:?}: the stop leaves work outstanding");
            match policy {
                LostWork::Discard => assert_eq!(
                    reissued, 0,
                    "{method:?}: {reissued} jobs handed discarded work out again"
                ),
                LostWork::Reissue => assert!(
                    reissued > jobs / 5,
                    "{method:?}: re-issue handed out only {reissued} of {jobs} jobs again"
                ),
            }
        }
    }
}

/// ETPF frames whose slice ends inside a pass have their holes in different places: each frame's walk
/// starts at its own offset (with one offset for all, every frame had the same hole pattern, and the
/// spatio-temporal reconstruction had nothing to borrow from a neighbour).
#[test]
fn etpf_frames_cut_short_have_different_hole_patterns() {
    let v = Volume::new(32, 32, 8).unwrap();
    // 1024 pixels a frame, 8 slices of 2 s at 256 samples/s: about half a pass each.
    let run = simulate(Method::Etpf, &v, 16.0, &[256.0], FaultModel::None);
    let n = 32 * 32;
    let masks: Vec<Vec<bool>> = run
        .spp
        .chunks(n)
        .map(|c| c.iter().map(|&s| s > 0).collect())
        .collect();
    for f in 0..7 {
        let (a, b) = (&masks[f], &masks[f + 1]);
        let sampled = |m: &Vec<bool>| m.iter().filter(|&&x| x).count();
        assert!(
            (200..900).contains(&sampled(a)),
            "frame {f}: {} of {n} pixels sampled (the slice should cut a pass)",
            sampled(a)
        );
        let both = a.iter().zip(b).filter(|(x, y)| **x && **y).count();
        let overlap = both as f64 / sampled(a).min(sampled(b)) as f64;
        assert!(
            overlap < 0.85,
            "frames {f} and {}: {:.0} % of the sampled pixels coincide",
            f + 1,
            overlap * 100.0
        );
    }
}
