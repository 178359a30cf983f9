//! The walk-order store (what MQS runs keep): every record lands where the frame-major store would say
//! it is, whatever the batches look like; frames come back out identical through snapshots, the
//! in-memory transpose and the bucketed one; a crash is recounted; a paper-sized store ingests with a
//! bounded resident set.

use std::time::Duration;

use gridlight_master::fault::FaultModel;
use gridlight_master::keys::Method;
use gridlight_master::sched::{Etpf, JobSizing, Mqs, Scheduler};
use gridlight_master::store::{
    FrameSnapshot, Ingestor, Layout, ResultBatch, RunKeys, RunState, Store, StoreError,
};
use gridlight_master::volume::Volume;

/// The resident-memory test samples the whole process: the others wait while it runs.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn alone() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

fn keys(w: u32, h: u32, f: u32, layout: &str) -> RunKeys {
    RunKeys {
        width: w,
        height: h,
        frames: f,
        first_frame: 0,
        layout: layout.into(),
        scene_hash: 0xfeed,
        method: Method::Mqs,
        faults: FaultModel::None,
        seed: 5,
        spp_per_pass: 1,
        scene: Default::default(),
        reconstruction: Default::default(),
        lost_work: Default::default(),
    }
}

/// A value that tells pixels and passes apart.
fn value(pixel: u64, salt: u64) -> [f32; 3] {
    let h = (pixel.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ salt.wrapping_mul(0xc2b2_ae3d_27d4_eb4f))
        >> 40;
    [h as f32 / 16777216.0, (pixel % 97) as f32, salt as f32]
}

fn batch(pixels: Vec<u64>, salt: u64, count: u32) -> ResultBatch {
    let n = pixels.len();
    ResultBatch {
        sums: pixels.iter().map(|&p| value(p, salt)).collect(),
        pixels,
        counts: vec![count; n],
    }
}

/// Batches of every shape a store can see: MQS jobs (consecutive walk runs, some spanning a pass's
/// wrap), ETPF jobs (a 2-D walk inside one frame), a shuffled batch, a job with holes, single pixels.
fn batches(v: &Volume) -> Vec<ResultBatch> {
    let sizing = JobSizing {
        min_pixels: 300,
        max_pixels: 300,
        initial_rate: 1e9,
        ..JobSizing::default()
    };
    let mut out = Vec::new();
    let mut mqs = Mqs::new(v.clone(), 1, 1e9, sizing.clone(), None);
    for k in 0..40 {
        let job = mqs.next_job(0, k as f64).unwrap();
        out.push(batch(job.pixels, k, 1));
    }
    let mut etpf = Etpf::new(v.clone(), 1, 1e3, sizing, None);
    for k in 0..5 {
        let job = etpf.next_job(0, k as f64).unwrap();
        out.push(batch(job.pixels, 100 + k, 2));
    }
    let mut shuffled: Vec<u64> = (0..v.len()).step_by(7).collect();
    let mut s = 0x2545_f491_4f6c_dd1du64;
    for i in (1..shuffled.len()).rev() {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        shuffled.swap(i, (s % (i as u64 + 1)) as usize);
    }
    out.push(batch(shuffled, 200, 3));
    let mut holed = Mqs::new(v.clone(), 1, 1e9, JobSizing::default(), None)
        .next_job(0, 0.0)
        .unwrap()
        .pixels;
    holed.retain(|&p| p % 5 != 0);
    out.push(batch(holed, 300, 1));
    out.push(batch(vec![v.len() - 1], 400, 1));
    out.push(batch(vec![0], 401, 1));
    out
}

fn assert_same(a: &FrameSnapshot, b: &FrameSnapshot, what: &str) {
    assert_eq!(a.spp, b.spp, "{what}: spp");
    assert_eq!(a.mean, b.mean, "{what}: mean");
}

/// Jobs larger than a grouped store's write windows (a deep GPU job): runs of thousands of records
/// per group, one of them across the end of a pass's walk.
fn big_jobs(v: &Volume) -> Vec<ResultBatch> {
    let sizing = JobSizing {
        min_pixels: 9000,
        max_pixels: 9000,
        initial_rate: 1e12,
        ..JobSizing::default()
    };
    let mut mqs = Mqs::new(v.clone(), 1, 1e9, sizing, None);
    let mut out = Vec::new();
    // Past pass 0 (a whole pass) into pass 1, which starts mid-walk and wraps.
    let mut taken = 0;
    while taken < v.len() + v.len() / 2 {
        let job = mqs.next_job(0, 0.0).unwrap();
        taken += job.pixels.len() as u64;
        out.push(batch(job.pixels, 500 + out.len() as u64, 1));
    }
    out
}

#[test]
fn walk_order_holds_exactly_what_frame_major_holds() {
    let _alone = alone();
    let dir = tempfile::tempdir().unwrap();
    // Groups of 4 frames hold 10 560 records (three write windows each, the groups' bounds not on the
    // windows' alignment).
    let (w, h, f) = (60, 44, 10);
    let v = Volume::new(w, h, f).unwrap();
    let mut fm = Store::create(
        &dir.path().join("fm.store"),
        keys(w, h, f, Layout::FRAME_MAJOR),
        RunState::default(),
    )
    .unwrap();
    let all: Vec<ResultBatch> = batches(&v).into_iter().chain(big_jobs(&v)).collect();
    for b in &all {
        fm.apply(b).unwrap();
    }
    for layout in ["walk", "walk-grouped-4", "walk-grouped-1"] {
        let walk_path = dir.path().join(format!("{layout}.store"));
        let mut walk =
            Store::create(&walk_path, keys(w, h, f, layout), RunState::default()).unwrap();
        assert_eq!(walk.layout(), layout);
        for b in &all {
            walk.apply(b).unwrap();
        }
        assert!(matches!(
            walk.apply(&batch(vec![3, v.len()], 0, 1)),
            Err(StoreError::OutOfRange { .. })
        ));
        assert_eq!(
            fm.state().accounting.samples_accepted,
            walk.state().accounting.samples_accepted
        );
        walk.sync_windows().unwrap();
        // Records are a permutation: the record of each pixel holds that pixel's sums.
        for i in 0..v.len() {
            assert_eq!(
                walk.records()[walk.record_of(i) as usize],
                fm.records()[i as usize],
                "{layout}: pixel {i}"
            );
        }
        assert_eq!(walk.frame_samples().unwrap(), fm.frame_samples().unwrap());
        for frame in 0..f {
            assert_same(&walk.snapshot(frame), &fm.snapshot(frame), "snapshot");
        }
        // Frames in order: the store's own groups, the one-walk transpose (all frames fit), and the
        // bucketed one (one frame per group, through files beside the store that are gone
        // afterwards).
        for budget in [u64::MAX, 64 << 20, 1, (w * h * 16 * 3) as u64] {
            let mut frames = walk.frames_with_budget(budget).unwrap();
            for frame in 0..f {
                assert_same(
                    &frames.take(frame).unwrap(),
                    &fm.snapshot(frame),
                    &format!("{layout}: frames(budget {budget}) frame {frame}"),
                );
            }
            drop(frames);
            let leftovers: Vec<_> = std::fs::read_dir(dir.path())
                .unwrap()
                .map(|e| e.unwrap().file_name().into_string().unwrap())
                .filter(|n| n.contains("transpose"))
                .collect();
            assert!(leftovers.is_empty(), "transpose files left: {leftovers:?}");
        }
        // The layout is part of the store: reopened, the same records are found, and further
        // results (now read into the windows from the file) add to them.
        walk.close().unwrap();
        let mut walk = Store::open(&walk_path).unwrap();
        assert_eq!(walk.layout(), layout);
        for frame in 0..f {
            assert_same(&walk.snapshot(frame), &fm.snapshot(frame), "reopened");
        }
        for b in &all {
            walk.apply(b).unwrap();
        }
        walk.flush().unwrap();
        let mut twice = Store::create(
            &dir.path().join(format!("{layout}-twice.store")),
            keys(w, h, f, Layout::FRAME_MAJOR),
            RunState::default(),
        )
        .unwrap();
        for b in all.iter().chain(&all) {
            twice.apply(b).unwrap();
        }
        for frame in 0..f {
            assert_same(
                &walk.snapshot(frame),
                &twice.snapshot(frame),
                "reopened, added to",
            );
        }
    }
}

/// Reading a grouped store's records while results sit in its write windows is a bug that stops,
/// not a silently stale frame.
#[test]
#[should_panic(expected = "still in its write windows")]
fn a_grouped_store_is_not_read_past_its_windows() {
    let dir = tempfile::tempdir().unwrap();
    let v = Volume::new(64, 48, 10).unwrap();
    let mut s = Store::create(
        &dir.path().join("g.store"),
        keys(64, 48, 10, "walk-grouped-4"),
        RunState::default(),
    )
    .unwrap();
    s.apply(&batches(&v)[0]).unwrap();
    let _ = s.snapshot(0);
}

/// The layout an MQS run gets: walk order while the volume's frames fit one group of the outputs'
/// budget, grouped by a power of two of frames beyond; ETPF frame-major.
#[test]
fn mqs_runs_get_a_grouped_store_when_their_frames_do_not_fit_one_group() {
    assert_eq!(Layout::for_method(Method::Mqs, 320, 240, 48), "walk");
    assert_eq!(
        Layout::for_method(Method::Mqs, 1024, 768, 720),
        "walk-grouped-4"
    );
    assert_eq!(
        Layout::for_method(Method::Mqs, 1920, 1080, 240),
        "walk-grouped-2"
    );
    assert_eq!(Layout::for_method(Method::Mqs, 1024, 768, 5), "walk");
    assert_eq!(
        Layout::for_method(Method::Etpf, 1024, 768, 720),
        "frame-major"
    );
    let dir = tempfile::tempdir().unwrap();
    for bad in ["walk-grouped-3", "walk-grouped-16", "walk-grouped-x"] {
        let p = dir.path().join("bad.store");
        let e = Store::create(&p, keys(64, 48, 10, bad), RunState::default()).unwrap_err();
        assert!(e.to_string().contains("power of two"), "{bad}: {e}");
        assert!(!p.exists());
    }
}

#[test]
fn a_crashed_walk_store_is_recounted() {
    let _alone = alone();
    let dir = tempfile::tempdir().unwrap();
    for layout in [Layout::WALK, "walk-grouped-2"] {
        let p = dir.path().join(format!("{layout}.store"));
        let v = Volume::new(17, 13, 5).unwrap();
        let mut s = Store::create(&p, keys(17, 13, 5, layout), RunState::default()).unwrap();
        s.flush().unwrap();
        let mut total = 0;
        for b in batches(&v) {
            total += b.samples();
            s.apply(&b).unwrap();
        }
        // Dropped without close: the header still says 0 samples.
        drop(s);
        let s = Store::open(&p).unwrap();
        assert_eq!(s.state().accounting.samples_accepted, total, "{layout}");
        assert_eq!(
            s.frame_samples().unwrap().iter().sum::<u64>(),
            total,
            "{layout}"
        );
    }
}

#[test]
fn an_unknown_layout_is_refused_and_leaves_no_file() {
    let _alone = alone();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("run.store");
    let e = Store::create(&p, keys(4, 4, 4, "zigzag"), RunState::default()).unwrap_err();
    assert!(
        e.to_string().contains("unknown record layout \"zigzag\""),
        "{e}"
    );
    assert!(!p.exists());
}

fn rss_mb() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap();
    let l = s.lines().find(|l| l.starts_with("VmRSS:")).unwrap();
    l.split_whitespace().nth(1).unwrap().parse::<f64>().unwrap() / 1024.0
}

/// The paper's size in walk order (11 GB, sparse): MQS jobs are contiguous record ranges, ingested with
/// the mapped pages given back as they fill, so the resident set stays far below the file.
#[test]
fn a_paper_sized_walk_store_stays_small_in_memory() {
    let _alone = alone();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("big.store");
    let v = Volume::new(1024, 768, 720).unwrap();
    let store =
        Store::create_sparse(&p, keys(1024, 768, 720, Layout::WALK), RunState::default()).unwrap();
    let before = rss_mb();
    let ing = Ingestor::start(store, 4, Duration::from_millis(200));
    let mut w = v.walker(2);
    let mut first = Vec::new();
    // 320 jobs of 65 536 pixels: 420 MB of records written, three times the resident budget, with
    // the resident set sampled while the consumer works.
    let mut peak = 0f64;
    for k in 0..320 {
        let pixels: Vec<u64> = (0..65_536).map(|_| v.index(w.next(&v).unwrap())).collect();
        if k == 0 {
            first = pixels[..1000].to_vec();
        }
        ing.submit(batch(pixels, 1, 1)).unwrap();
        peak = peak.max(rss_mb() - before);
    }
    let store = ing.finish().unwrap();
    eprintln!("walk store 11 GB (sparse), 420 MB written: peak resident growth {peak:.1} MB");
    assert!(peak < 200.0, "resident memory grew by {peak:.1} MB");
    assert!(
        peak > 20.0,
        "the resident set was sampled while pages were mapped ({peak:.1} MB)"
    );
    assert_eq!(store.state().accounting.samples_accepted, 320 * 65_536);
    for &i in &first {
        let r = store.records()[store.record_of(i) as usize];
        assert_eq!((r.count, r.sum), (1, value(i, 1)), "pixel {i}");
    }
}

/// MQS jobs name their records once the scheduler knows the store's walk (`Job::first_record`), and
/// the store applies them as a plain run; a wrong name is caught by the store's end check and the batch
/// still lands exactly where it belongs.
#[test]
fn named_records_are_used_when_right_and_caught_when_wrong() {
    let _alone = alone();
    use gridlight_master::store::{Counts, PackedBatch};
    let dir = tempfile::tempdir().unwrap();
    let (w, h, f) = (19, 11, 6);
    let v = Volume::new(w, h, f).unwrap();
    let mut walk = Store::create(
        &dir.path().join("walk.store"),
        keys(w, h, f, Layout::WALK),
        RunState::default(),
    )
    .unwrap();
    let mut fm = Store::create(
        &dir.path().join("fm.store"),
        keys(w, h, f, Layout::FRAME_MAJOR),
        RunState::default(),
    )
    .unwrap();
    let order = walk
        .walk_order()
        .expect("a walk-order store has a walk index");
    assert!(fm.walk_order().is_none());
    let sizing = JobSizing {
        min_pixels: 333,
        max_pixels: 333,
        initial_rate: 1e9,
        ..JobSizing::default()
    };
    let mut mqs = Mqs::new(v.clone(), 1, 1e9, sizing, None);
    mqs.use_walk_order(order.clone());
    let packed = |pixels: &[u64], salt: u64, first_record| PackedBatch {
        pixels: pixels.to_vec(),
        sums: bytes::Bytes::from(
            pixels
                .iter()
                .flat_map(|&p| value(p, salt))
                .flat_map(|x| x.to_le_bytes())
                .collect::<Vec<u8>>(),
        ),
        counts: Counts::Each(1),
        first_record,
        job: None,
    };
    let mut wraps = 0;
    for k in 0..30u64 {
        let job = mqs.next_job(0, k as f64).unwrap();
        let first = job
            .first_record
            .expect("an MQS job over a walk store names its records");
        for (j, &p) in job.pixels.iter().enumerate() {
            assert_eq!(
                order.rank(p),
                (first + j as u64) % v.len(),
                "job {k} pixel {j}"
            );
        }
        wraps += (first + job.pixels.len() as u64 > v.len()) as u32;
        // Every third job claims the wrong first record: the store must not believe it.
        let claim = if k % 3 == 2 {
            Some((first + 1) % v.len())
        } else {
            Some(first)
        };
        walk.apply_packed(&packed(&job.pixels, k, claim)).unwrap();
        fm.apply_packed(&packed(&job.pixels, k, None)).unwrap();
    }
    assert!(wraps > 0, "some job crossed the walk's end");
    for i in 0..v.len() {
        assert_eq!(
            walk.records()[walk.record_of(i) as usize],
            fm.records()[i as usize],
            "pixel {i}"
        );
    }
    assert_eq!(
        walk.state().accounting.samples_accepted,
        fm.state().accounting.samples_accepted
    );
}

fn filled(dir: &std::path::Path, layout: &str, (w, h, f): (u32, u32, u32)) -> Store {
    let mut s = Store::create(
        &dir.join("s.store"),
        keys(w, h, f, layout),
        RunState::default(),
    )
    .unwrap();
    let n = w as u64 * h as u64 * f as u64;
    let mut b = batch((0..n).collect(), 3, 1);
    b.counts = (0..n).map(|i| 1 + (i % 3) as u32).collect();
    s.apply(&b).unwrap();
    s
}

/// A monitor's reader (pread beside ingestion) sees what the ingestion thread's snapshot sees, in
/// both layouts.
#[test]
fn the_frame_reader_reads_what_a_snapshot_holds() {
    let _one = alone();
    for layout in ["frame-major", "walk"] {
        let dir = tempfile::tempdir().unwrap();
        let s = filled(dir.path(), layout, (37, 23, 5));
        let r = gridlight_master::peek::FrameReader::new(&s).unwrap();
        assert!(
            !r.frames_are_scattered(),
            "a small store is read through its snapshots"
        );
        for f in 0..5 {
            assert_eq!(r.read(f, 1).unwrap(), s.snapshot(f), "{layout} frame {f}");
        }
    }
}

/// A stepped read takes the pixel in the middle of each step × step block (clamped to the frame).
#[test]
fn a_stepped_read_takes_the_middle_of_each_block() {
    let _one = alone();
    let dir = tempfile::tempdir().unwrap();
    let s = filled(dir.path(), "walk", (37, 23, 5));
    let r = gridlight_master::peek::FrameReader::new(&s).unwrap();
    let full = s.snapshot(3);
    for step in [2u32, 3, 4, 16, 64] {
        let p = r.read(3, step).unwrap();
        assert_eq!(
            (p.width, p.height),
            (37u32.div_ceil(step), 23u32.div_ceil(step))
        );
        for j in 0..p.height {
            for i in 0..p.width {
                let (x, y) = ((i * step + step / 2).min(36), (j * step + step / 2).min(22));
                let (o, src) = ((j * p.width + i) as usize, (y * 37 + x) as usize);
                assert_eq!(p.mean[o], full.mean[src], "step {step} ({i}, {j})");
                assert_eq!(p.spp[o], full.spp[src], "step {step} ({i}, {j})");
            }
        }
    }
}
