//! The memory-mapped store: round trip, resume without double counting, torn and foreign files refused,
//! bounded queue ingestion, and resident memory far below a large store's size.

use std::time::Duration;

use gridlight_master::fault::FaultModel;
use gridlight_master::keys::{Method, SchedulerState};
use gridlight_master::sched::{JobSizing, Mqs, Scheduler};
use gridlight_master::store::{Ingestor, ResultBatch, RunKeys, RunState, Store, StoreError};
use gridlight_master::volume::Volume;

fn keys(w: u32, h: u32, f: u32) -> RunKeys {
    RunKeys {
        width: w,
        height: h,
        frames: f,
        first_frame: 0,
        layout: "frame-major".into(),
        scene_hash: 0xfeed,
        method: Method::Mqs,
        faults: FaultModel::Random { p: 0.25 },
        seed: 5,
        spp_per_pass: 2,
        scene: Default::default(),
        reconstruction: Default::default(),
        lost_work: Default::default(),
    }
}

#[test]
fn round_trip_and_reopen() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("run.store");
    let mut s = Store::create(
        &p,
        keys(4, 3, 2),
        RunState {
            deadline_unix_ms: 1234,
            ..RunState::default()
        },
    )
    .unwrap();
    s.apply(&ResultBatch {
        pixels: vec![0, 13, 23],
        sums: vec![[1.0, 2.0, 3.0], [4.0; 3], [0.5; 3]],
        counts: vec![2, 4, 1],
    })
    .unwrap();
    s.apply(&ResultBatch {
        pixels: vec![13],
        sums: vec![[2.0; 3]],
        counts: vec![2],
    })
    .unwrap();
    assert!(matches!(
        s.apply(&ResultBatch {
            pixels: vec![1, 24],
            sums: vec![[1.0; 3]; 2],
            counts: vec![1; 2]
        }),
        Err(StoreError::OutOfRange { index: 24, .. })
    ));
    s.close().unwrap();
    let s = Store::open(&p).unwrap();
    assert_eq!(s.keys(), &keys(4, 3, 2));
    assert_eq!(s.state().deadline_unix_ms, 1234);
    assert_eq!(s.state().accounting.samples_accepted, 9);
    let r = s.records();
    assert_eq!(r[13].count, 6);
    assert_eq!(r[13].sum, [6.0; 3]);
    assert_eq!(r[1].count, 0, "a refused batch changes nothing");
    let snap = s.snapshot(1);
    assert_eq!(snap.spp[13 - 12], 6);
    assert_eq!(snap.mean[13 - 12], [1.0; 3]);
}

#[test]
fn creating_over_an_existing_store_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("run.store");
    Store::create(&p, keys(2, 2, 1), RunState::default())
        .unwrap()
        .close()
        .unwrap();
    assert!(matches!(
        Store::create(&p, keys(2, 2, 1), RunState::default()),
        Err(StoreError::Exists { .. })
    ));
}

#[test]
fn torn_foreign_and_truncated_files_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("run.store");
    let mut s = Store::create(&p, keys(8, 8, 2), RunState::default()).unwrap();
    s.apply(&ResultBatch {
        pixels: vec![5],
        sums: vec![[1.0; 3]],
        counts: vec![1],
    })
    .unwrap();
    s.close().unwrap();
    let good = std::fs::read(&p).unwrap();

    // One header copy torn: the other one still opens.
    let mut one = good.clone();
    one[16 * 1024 + 100] ^= 0xff;
    one[100] ^= 0xff;
    std::fs::write(&p, &one).unwrap();
    assert!(
        matches!(Store::open(&p), Err(StoreError::Torn { .. })),
        "both copies damaged"
    );
    let mut half = good.clone();
    half[16 * 1024 + 100] ^= 0xff; // damage slot B only
    std::fs::write(&p, &half).unwrap();
    let reopened = Store::open(&p).expect("slot A survives");
    assert_eq!(reopened.records()[5].count, 1);
    drop(reopened);

    let mut foreign = good.clone();
    foreign[..8].copy_from_slice(b"NOTMINE!");
    foreign[16 * 1024..16 * 1024 + 8].copy_from_slice(b"NOTMINE!");
    std::fs::write(&p, &foreign).unwrap();
    assert!(matches!(Store::open(&p), Err(StoreError::Foreign { .. })));

    std::fs::write(&p, &good[..good.len() - 20]).unwrap();
    let e = Store::open(&p).unwrap_err();
    assert!(e.to_string().contains("truncated"), "{e}");
    std::fs::write(&p, b"short").unwrap();
    assert!(Store::open(&p).is_err());
    assert!(Store::open(&dir.path().join("absent.store")).is_err());
}

/// A run killed mid-pass and resumed: the scheduler restarts at a pass that no job came from, so no pixel
/// receives a sample index twice, and the counters are recounted from the records.
#[test]
fn resume_never_counts_a_sample_twice() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("run.store");
    let v = Volume::new(10, 10, 3).unwrap();
    let sizing = JobSizing {
        min_pixels: 40,
        max_pixels: 40,
        initial_rate: 1e6,
        ..JobSizing::default()
    };
    // Which sample indices each pixel has received.
    let mut seen: Vec<Vec<u32>> = vec![Vec::new(); v.len() as usize];
    let apply = |seen: &mut Vec<Vec<u32>>, s: &mut Store, job: &gridlight_master::job::Job| {
        for &px in &job.pixels {
            for j in job.first_sample..job.first_sample + job.spp {
                assert!(
                    !seen[px as usize].contains(&j),
                    "pixel {px} got sample {j} twice"
                );
                seen[px as usize].push(j);
            }
        }
        let n = job.pixels.len();
        s.apply(&ResultBatch {
            pixels: job.pixels.clone(),
            sums: vec![[1.0; 3]; n],
            counts: vec![job.spp; n],
        })
        .unwrap();
    };
    let mut store = Store::create(&p, keys(10, 10, 3), RunState::default()).unwrap();
    let mut sched = Mqs::new(v.clone(), 2, 1e9, sizing.clone(), None);
    for k in 0..20 {
        let job = sched.next_job(0, k as f64).unwrap();
        // The pass is made durable before its job leaves (what the control plane does).
        store.state_mut().scheduler = sched.state();
        store.flush().unwrap();
        apply(&mut seen, &mut store, &job);
    }
    // Crash: the store is dropped without close; the last results may be ahead of the header.
    drop(store);
    let mut store = Store::open(&p).unwrap();
    let total: u64 = seen.iter().map(|s| s.len() as u64).sum();
    assert_eq!(
        store.state().accounting.samples_accepted,
        total,
        "counters recounted from the records"
    );
    let state: SchedulerState = store.state().scheduler.clone();
    let mut sched = Mqs::new(v, 2, 1e9, sizing, Some(&state));
    for k in 0..20 {
        let job = sched.next_job(0, k as f64).unwrap();
        apply(&mut seen, &mut store, &job);
    }
    let max = store.records().iter().map(|r| r.count).max().unwrap();
    assert!(
        max as u64 <= 2 * sched.passes(),
        "no pixel above passes × spp per pass"
    );
    assert_eq!(
        store.records().iter().map(|r| r.count as u64).sum::<u64>(),
        store.state().accounting.samples_accepted
    );
}

#[test]
fn ingestion_through_the_bounded_queue() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("run.store");
    let store = Store::create(&p, keys(16, 16, 4), RunState::default()).unwrap();
    let ing = Ingestor::start(store, 2, Duration::from_millis(50));
    let producers: Vec<_> = (0..4)
        .map(|t| {
            let pixels: Vec<u64> = (0..1024).filter(|i| i % 4 == t).collect();
            (pixels.len(), pixels)
        })
        .collect();
    std::thread::scope(|scope| {
        for (n, pixels) in &producers {
            let ing = &ing;
            scope.spawn(move || {
                for _ in 0..25 {
                    ing.submit(ResultBatch {
                        pixels: pixels.clone(),
                        sums: vec![[0.5; 3]; *n],
                        counts: vec![1; *n],
                    })
                    .unwrap();
                }
            });
        }
    });
    let snap = ing.snapshot(3).unwrap();
    assert!(
        snap.spp.iter().all(|&s| s == 25),
        "every queued result applied before the snapshot"
    );
    let store = ing.finish().unwrap();
    assert_eq!(store.state().accounting.samples_accepted, 25 * 1024);
    store.close().unwrap();
}

fn rss_mb() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap();
    let l = s.lines().find(|l| l.starts_with("VmRSS:")).unwrap();
    l.split_whitespace().nth(1).unwrap().parse::<f64>().unwrap() / 1024.0
}

/// A 1024×768×720 store (11 GB, sparse) fed Sobol-scattered results: resident memory stays far below
/// the file size because mapped pages are released at every flush.
#[test]
fn resident_memory_stays_bounded_on_a_large_store() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("big.store");
    let v = Volume::new(1024, 768, 720).unwrap();
    let store = Store::create_sparse(&p, keys(1024, 768, 720), RunState::default()).unwrap();
    let before = rss_mb();
    let ing = Ingestor::start(store, 4, Duration::from_millis(200));
    let mut w = v.walker(0);
    // 40 000 pixels per batch × 12 batches, scattered over every frame: each touches its own page.
    for _ in 0..12 {
        let pixels: Vec<u64> = (0..40_000).map(|_| v.index(w.next(&v).unwrap())).collect();
        let n = pixels.len();
        ing.submit(ResultBatch {
            pixels,
            sums: vec![[1.0; 3]; n],
            counts: vec![1; n],
        })
        .unwrap();
        ing.flush().unwrap().unwrap();
    }
    let store = ing.finish().unwrap();
    let grown = rss_mb() - before;
    eprintln!(
        "store {} MB on disk (sparse), resident growth {grown:.1} MB",
        (v.len() * 20) >> 20
    );
    assert!(grown < 256.0, "resident memory grew by {grown:.1} MB");
    assert_eq!(store.state().accounting.samples_accepted, 480_000);
}

/// Outputs of a run: EXR frames with the five channels, PNG previews, and a summary whose figures agree
/// with the store.
#[test]
fn outputs_reconstruct_and_summarise() {
    use gridlight_master::keys::Reconstruction;
    use gridlight_master::run::{RunFacts, write_outputs};
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("run.store");
    let mut s = Store::create(&p, keys(8, 6, 3), RunState::default()).unwrap();
    // Frame 0 fully sampled, frame 1 one pixel, frame 2 nothing.
    let mut b = ResultBatch::default();
    for i in 0..48u64 {
        b.pixels.push(i);
        b.sums.push([2.0, 1.0, 0.5]);
        b.counts.push(2);
    }
    b.pixels.push(48 + 20);
    b.sums.push([3.0; 3]);
    b.counts.push(1);
    s.apply(&b).unwrap();
    s.state_mut().accounting.samples_rejected = 7;
    let out = dir.path().join("out");
    let sum = write_outputs(
        &s,
        &out,
        Reconstruction::Nearest,
        &RunFacts {
            deadline_s: 10.0,
            elapsed_s: 9.5,
            passes: 2,
            fps: 24.0,
        },
    )
    .unwrap();
    assert_eq!(sum.fps, 24.0);
    assert_eq!(sum.accounting.samples_accepted, 97);
    assert_eq!(sum.accounting.samples_rejected, 7);
    assert_eq!((sum.min_spp, sum.max_spp), (0, 2));
    assert_eq!(sum.reconstructed_pixels, 47 + 48);
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    for key in [
        "deadline_s",
        "elapsed_s",
        "frames",
        "width",
        "height",
        "samples_accepted",
        "samples_rejected",
        "samples_lost",
        "passes",
        "spp_per_pass",
        "min_spp",
        "mean_spp",
        "max_spp",
        "reconstructed_pixels",
        "fps",
    ] {
        assert!(json.get(key).is_some(), "summary.json lacks {key}");
    }
    for f in 0..3 {
        assert!(out.join(format!("frame_{f:04}.png")).is_file());
        let img =
            gridlight_frames::read_exr(&gridlight_frames::frame_path(&out, f, "exr")).unwrap();
        let names: Vec<&str> = img.channels.iter().map(|(n, _)| n.as_str()).collect();
        for n in ["R", "G", "B", "spp", "reconstructed"] {
            assert!(names.contains(&n), "frame {f} lacks channel {n}: {names:?}");
        }
    }
    // Frame 1's single sample fills the whole frame by nearest neighbour.
    let img = gridlight_frames::read_exr(&out.join("frame_0001.exr")).unwrap();
    assert!(img.channel("R").unwrap()[..48].iter().all(|&r| r == 3.0));
}

/// The written frames are the reconstruction of the store's frames, each with its own neighbours,
/// whichever thread reconstructed it: every frame's EXR equals `recon::each_frame` of the store bit for
/// bit (a frame given the wrong neighbours borrows other pixels and differs).
#[test]
fn written_frames_equal_the_reconstruction_of_their_neighbourhood() {
    use gridlight_master::keys::Reconstruction;
    use gridlight_master::recon::reconstruct;
    use gridlight_master::run::{RunFacts, write_outputs};
    let dir = tempfile::tempdir().unwrap();
    let (w, h, frames) = (9u32, 7u32, 11u32);
    let mut s = Store::create(
        &dir.path().join("run.store"),
        keys(w, h, frames),
        RunState::default(),
    )
    .unwrap();
    // A third of the pixels, differently in each frame, with values that say where they came from.
    let mut b = ResultBatch::default();
    for i in 0..(w * h * frames) as u64 {
        if i.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 62 == 0 {
            b.pixels.push(i);
            b.sums.push([i as f32, (i % 13) as f32, 1.0]);
            b.counts.push(1 + (i % 3) as u32);
        }
    }
    s.apply(&b).unwrap();
    let facts = RunFacts {
        deadline_s: 10.0,
        elapsed_s: 9.5,
        passes: 1,
        fps: 24.0,
    };
    let mut images = Vec::new();
    for how in [Reconstruction::SpatioTemporal, Reconstruction::Nearest] {
        let out = dir.path().join(how.label());
        let sum = write_outputs(&s, &out, how, &facts).unwrap();
        assert_eq!(sum.reconstruction, how.label());
        let written: gridlight_frames::Summary =
            serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
        assert_eq!(written.reconstruction, how.label());
        // Each frame from the store's own snapshots of it and its neighbours, not through the windows.
        let snaps: Vec<_> = (0..frames).map(|f| s.snapshot(f)).collect();
        let mut expected = Vec::new();
        let mut filled = 0u64;
        for f in 0..frames as usize {
            let rec = reconstruct(
                &snaps[f],
                f.checked_sub(1).map(|p| &snaps[p]),
                snaps.get(f + 1),
                how,
            );
            filled += rec.filled.iter().filter(|&&f| f).count() as u64;
            expected.push(rec.rgb);
        }
        assert_eq!(sum.reconstructed_pixels, filled);
        for (f, want) in expected.iter().enumerate() {
            let img =
                gridlight_frames::read_exr(&gridlight_frames::frame_path(&out, f as u32, "exr"))
                    .unwrap();
            let channel = |name: &str| img.channel(name).unwrap().to_vec();
            let (r, g, bl) = (channel("R"), channel("G"), channel("B"));
            for (i, p) in want.iter().enumerate() {
                assert_eq!([r[i], g[i], bl[i]], *p, "{how:?} frame {f} pixel {i}");
            }
        }
        images.push(expected);
    }
    // The flag reaches the pixels: the paper's nearest fill differs from borrowing a neighbour frame's.
    assert_ne!(images[0], images[1]);
}

/// A frame that cannot be written stops the outputs with that frame's path in the error, whichever
/// writer thread met it, and no summary claims a complete run.
#[test]
fn a_frame_that_cannot_be_written_is_an_error_naming_it() {
    use gridlight_master::keys::Reconstruction;
    use gridlight_master::run::{RunFacts, write_outputs};
    let dir = tempfile::tempdir().unwrap();
    let mut s = Store::create(
        &dir.path().join("run.store"),
        keys(8, 6, 12),
        RunState::default(),
    )
    .unwrap();
    let mut b = ResultBatch::default();
    for i in 0..8 * 6 * 12u64 {
        b.pixels.push(i);
        b.sums.push([1.0; 3]);
        b.counts.push(1);
    }
    s.apply(&b).unwrap();
    let out = dir.path().join("out");
    // A non-empty folder where frame 5's EXR goes: renaming the finished file onto it fails.
    std::fs::create_dir_all(out.join("frame_0005.exr").join("occupied")).unwrap();
    let facts = RunFacts {
        deadline_s: 10.0,
        elapsed_s: 9.5,
        passes: 1,
        fps: 24.0,
    };
    let err = write_outputs(&s, &out, Reconstruction::Nearest, &facts)
        .expect_err("frame 5 cannot be written")
        .to_string();
    assert!(err.contains("frame_0005.exr"), "{err}");
    assert!(!out.join("summary.json").exists());
    assert!(
        out.join("frame_0000.png").is_file(),
        "frames before it are written"
    );
    assert!(
        !out.join("frame_0005.exr.partial").exists(),
        "no torn file left"
    );
}

/// When every writer thread has stopped at an error, the outputs end with that error. (The reading
/// side once waited on a full queue nobody emptied; whether this test meets that depends on timing —
/// `tests/tests/disk.rs`'s full-disk run met it every time.)
#[test]
fn outputs_end_when_every_writer_has_failed() {
    use gridlight_master::keys::Reconstruction;
    use gridlight_master::run::{RunFacts, write_outputs};
    let dir = tempfile::tempdir().unwrap();
    let s = Store::create(
        &dir.path().join("run.store"),
        keys(512, 384, 40),
        RunState::default(),
    )
    .unwrap();
    let out = dir.path().join("out");
    // Frames large enough that the reading side fills the queue before a writer meets its error.
    for f in 0..40 {
        std::fs::create_dir_all(out.join(format!("frame_{f:04}.exr")).join("occupied")).unwrap();
    }
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let facts = RunFacts {
            deadline_s: 10.0,
            elapsed_s: 9.5,
            passes: 1,
            fps: 24.0,
        };
        let _ = tx.send(
            write_outputs(&s, &out, Reconstruction::Nearest, &facts).map_err(|e| e.to_string()),
        );
    });
    let got = rx
        .recv_timeout(std::time::Duration::from_secs(60))
        .expect("write_outputs returned within 60 s");
    let err = got.expect_err("no frame can be written");
    assert!(err.contains("frame_00"), "{err}");
}

/// The store's variance estimates: results of one grey sample each give the unbiased sample variance
/// of their luminances; fewer than two results give none; every layout answers in volume index order
/// (a walk-order store's records lie elsewhere), and the frame snapshot's standard error is √(σ̂²/N).
#[test]
fn estimates_are_the_sample_variance_in_volume_order() {
    let dir = tempfile::tempdir().unwrap();
    for layout in ["frame-major", "walk"] {
        let p = dir.path().join(format!("{layout}.store"));
        let k = RunKeys {
            layout: layout.into(),
            spp_per_pass: 1,
            ..keys(8, 4, 3)
        };
        let mut s = Store::create(&p, k, RunState::default()).unwrap();
        // Pixel 37 (frame 1): luminances 1, 2, 4; pixel 90: one result; pixel 5: 3 and 3.
        for (px, v) in [
            (37u64, 1.0f32),
            (37, 2.0),
            (37, 4.0),
            (90, 7.0),
            (5, 3.0),
            (5, 3.0),
        ] {
            s.apply(&ResultBatch {
                pixels: vec![px],
                sums: vec![[v; 3]],
                counts: vec![1],
            })
            .unwrap();
        }
        s.sync_windows().unwrap();
        let e = s.estimates(1);
        assert_eq!(e.len(), 96);
        assert_eq!(
            (e.count[37], e.count[90], e.count[5], e.count[0]),
            (3, 1, 2, 0)
        );
        // Mean 7/3; Σ(x − m)² = 16/9 + 1/9 + 25/9 = 42/9 over k − 1 = 2.
        let want = 42.0 / 9.0 / 2.0;
        assert!(
            (e.variance[37] - want).abs() < 1e-5,
            "{layout}: {}",
            e.variance[37]
        );
        assert!(
            e.variance[90].is_nan() && e.variance[0].is_nan(),
            "{layout}"
        );
        assert_eq!(e.variance[5], 0.0, "{layout}");
        // The progress reports' mean squared error: pixel 37's σ̂²/N and pixel 5's 0, over two.
        let mse = s.mean_error_sq(1).unwrap();
        assert!(
            (mse - (want as f64 / 3.0) / 2.0).abs() < 1e-6,
            "{layout}: {mse}"
        );
        let snap = s.snapshot(1);
        let se = snap.error[37 - 32];
        assert!((se - (want / 3.0).sqrt()).abs() < 1e-5, "{layout}: {se}");
        assert_eq!(snap.error[0], gridlight_master::store::UNKNOWN_ERROR);
    }
}
