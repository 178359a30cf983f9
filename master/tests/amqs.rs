//! Adaptive MQS against a synthetic volume whose pixels' noise is known: it puts its samples where the
//! variance is, lowers the volume's summed error against MQS at the same number of samples, keeps
//! every pixel's samples a prefix of its sequence under faults, gives every pixel the floor before any
//! pixel more, and resumes from the store's counts.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use gridlight_master::estimates::Estimates;
use gridlight_master::fault::{FaultInjector, FaultModel};
use gridlight_master::job::{Job, Outcome};
use gridlight_master::keys::{Method, SchedulerState};
use gridlight_master::sched::{Amqs, DEFAULT_FLOOR, JobSizing, Scheduler};
use gridlight_master::store::Record;
use gridlight_master::volume::Volume;

/// A sample's luminance: a pure function of (pixel, sample index), mean 1, standard deviation
/// `sigma(pixel)` (a uniform variate scaled to it).
fn sample(pixel: u64, index: u32, sigma: f32) -> f32 {
    let mut h = pixel
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(index as u64 * 0xD1B5_4A32_D192_ED03);
    h ^= h >> 31;
    h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    h ^= h >> 29;
    let u = (h >> 40) as f32 / (1u64 << 24) as f32; // [0, 1)
    1.0 + sigma * (u - 0.5) * 12f32.sqrt()
}

struct Run {
    records: Arc<Mutex<Vec<Record>>>,
    /// Per pixel: the sample indices accepted.
    indices: Vec<Vec<u32>>,
    /// Pixels whose last handed-out work never came back accepted.
    unfinished: Vec<bool>,
    accepted: u64,
    /// Whether some job handed a pixel more than the floor while another was below it.
    floor_broken: bool,
}

/// Workers of `speeds` (samples/s) ask whenever free; results arrive after samples/speed seconds and
/// are accepted unless the fault model rejects them (or they come after the deadline). Accepted
/// results go into `records` as the store would add them; `lum(pixel, index)` is a sample's luminance.
fn simulate(
    mut sched: Box<dyn Scheduler>,
    volume: &Volume,
    deadline: f64,
    speeds: &[f64],
    faults: FaultModel,
    lum: &dyn Fn(u64, u32) -> f32,
    records: Arc<Mutex<Vec<Record>>>,
    spp_per_pass: u32,
) -> Run {
    let source = records.clone();
    sched.use_estimates(Box::new(move || {
        let recs = source.lock().unwrap();
        Ok(Estimates {
            count: recs.iter().map(|r| r.count).collect(),
            variance: recs
                .iter()
                .map(|r| r.variance(spp_per_pass).unwrap_or(f32::NAN))
                .collect(),
        })
    }));
    let n = volume.len() as usize;
    let mut run = Run {
        records,
        indices: vec![Vec::new(); n],
        unfinished: vec![false; n],
        accepted: 0,
        floor_broken: false,
    };
    let mut handed = vec![0u32; n];
    let floor = DEFAULT_FLOOR as u32 * spp_per_pass;
    let mut below = n;
    let mut inject = FaultInjector::new(faults, 7);
    let mut free_at = vec![0.0f64; speeds.len()];
    let mut idle = vec![false; speeds.len()];
    loop {
        let Some(w) = (0..speeds.len())
            .filter(|&w| !idle[w])
            .min_by(|&a, &b| free_at[a].total_cmp(&free_at[b]).then(a.cmp(&b)))
        else {
            break;
        };
        let now = free_at[w];
        let Some(job) = sched.next_job(w as u64, now) else {
            idle[w] = true;
            continue;
        };
        check_floor(&job, &mut handed, &mut below, floor, &mut run.floor_broken);
        let done = now + job.samples() as f64 / speeds[w];
        free_at[w] = done;
        sched.observe_render(w as u64, job.samples(), job.samples() as f64 / speeds[w]);
        let accepted = done <= deadline && !inject.reject(done, deadline);
        for &p in &job.pixels {
            run.unfinished[p as usize] = !accepted;
        }
        if accepted {
            let mut recs = run.records.lock().unwrap();
            for (k, &p) in job.pixels.iter().enumerate() {
                let first = job.first_of(k);
                let sum: f32 = (first..first + job.spp).map(|i| lum(p, i)).sum();
                // As the store adds a result: a grey of luminance `sum`.
                let mean = sum / job.spp as f32;
                let r = &mut recs[p as usize];
                r.sum = r.sum.map(|c| c + sum);
                r.count += job.spp;
                r.lum_sq += job.spp as f32 * mean * mean;
                run.indices[p as usize].extend(first..first + job.spp);
            }
            run.accepted += job.samples();
        }
        let outcome = if accepted {
            Outcome::Accepted { at: done }
        } else {
            Outcome::Rejected { at: done }
        };
        sched.on_outcome(&job, outcome);
    }
    run
}

/// Records the visits `job` hands out (`handed`: samples per pixel, `below`: pixels short of the floor);
/// a visit past the floor while some pixel is short of it breaks the floor.
fn check_floor(job: &Job, handed: &mut [u32], below: &mut usize, floor: u32, broken: &mut bool) {
    for (k, &p) in job.pixels.iter().enumerate() {
        if job.first_of(k) >= floor && *below > 0 {
            *broken = true;
        }
        let h = &mut handed[p as usize];
        let was_below = *h < floor;
        *h = (*h).max(job.first_of(k) + job.spp);
        if was_below && *h >= floor {
            *below -= 1;
        }
    }
}

/// A 32×32×4 volume whose left half is 20× noisier than its right half.
fn two_halves() -> (Volume, impl Fn(u64) -> f32) {
    let v = Volume::new(32, 32, 4).unwrap();
    let sigma = |p: u64| if p % 32 < 16 { 1.0 } else { 0.05 };
    (v, sigma)
}

fn records(v: &Volume) -> Arc<Mutex<Vec<Record>>> {
    Arc::new(Mutex::new(vec![Record::default(); v.len() as usize]))
}

fn sizing(deadline: f64, speed: f64) -> JobSizing {
    JobSizing {
        target_seconds: deadline / 200.0,
        min_pixels: 16,
        initial_rate: speed,
        ..JobSizing::default()
    }
}

/// The volume's mean squared error of the pixel means, from the true noise: Σ σ²/n over pixels / n.
fn expected_mse(run: &Run, sigma: &dyn Fn(u64) -> f32) -> f64 {
    let n = run.indices.len();
    (0..n)
        .map(|p| {
            let c = run.indices[p].len().max(1) as f64;
            (sigma(p as u64) as f64).powi(2) / c
        })
        .sum::<f64>()
        / n as f64
}

fn run_method(method: Method, faults: FaultModel) -> (Run, Volume) {
    run_method_spp(method, faults, 1)
}

/// `method` on [`two_halves`] with visits of `spp_per_pass` samples (the same deadline and grid).
fn run_method_spp(method: Method, faults: FaultModel, spp_per_pass: u32) -> (Run, Volume) {
    let (v, sigma) = two_halves();
    let run = run_on(
        method,
        &v,
        20.0,
        faults,
        &|p, i| sample(p, i, sigma(p)),
        spp_per_pass,
    );
    (run, v)
}

/// `method` on `v` to `deadline` on two workers of 4000 and 2500 samples/s, samples from `lum`.
fn run_on(
    method: Method,
    v: &Volume,
    deadline: f64,
    faults: FaultModel,
    lum: &dyn Fn(u64, u32) -> f32,
    spp_per_pass: u32,
) -> Run {
    let speeds = [4000.0, 2500.0];
    let sched = gridlight_master::sched::scheduler(
        method,
        v.clone(),
        spp_per_pass,
        deadline,
        sizing(deadline, speeds[0]),
        None,
    );
    let recs = records(v);
    simulate(sched, v, deadline, &speeds, faults, lum, recs, spp_per_pass)
}

fn mean_spp(run: &Run, which: impl Fn(u64) -> bool) -> f64 {
    let (mut s, mut n) = (0usize, 0usize);
    for (p, ix) in run.indices.iter().enumerate() {
        if which(p as u64) {
            s += ix.len();
            n += 1;
        }
    }
    s as f64 / n as f64
}

/// Where the noise is 20× higher, AMQS puts several times the samples (the MSE-optimal ratio is 20:
/// the floor and the prior hold it back), and the volume's error of the means at the same number of
/// samples falls well below MQS's uniform one: with ~32 spp on average and the floor of 4, the best
/// allocation (n ∝ σ, at least 4) reaches 0.55× of it.
#[test]
fn amqs_puts_its_samples_where_the_variance_is() {
    let (_, sigma) = two_halves();
    let (mqs, _) = run_method(Method::Mqs, FaultModel::None);
    let (amqs, _) = run_method(Method::Amqs, FaultModel::None);
    let noisy = mean_spp(&amqs, |p| p % 32 < 16);
    let calm = mean_spp(&amqs, |p| p % 32 >= 16);
    assert!(
        noisy > 4.0 * calm,
        "noisy half {noisy:.1} spp, calm half {calm:.1} spp"
    );
    let min = amqs.indices.iter().map(Vec::len).min().unwrap();
    assert!(
        min >= DEFAULT_FLOOR as usize,
        "a pixel has only {min} samples"
    );
    // Same grid, same deadline: the same work within a few per cent.
    let ratio = amqs.accepted as f64 / mqs.accepted as f64;
    assert!(
        (0.97..1.03).contains(&ratio),
        "samples AMQS/MQS = {ratio:.3}"
    );
    let (e_mqs, e_amqs) = (expected_mse(&mqs, &sigma), expected_mse(&amqs, &sigma));
    assert!(
        e_amqs < 0.7 * e_mqs,
        "MSE of the means: AMQS {e_amqs:.3e}, MQS {e_mqs:.3e} ({:.2}×)",
        e_amqs / e_mqs
    );
    assert!(
        !amqs.floor_broken,
        "a pixel got more than the floor before another had it"
    );
}

/// Under faults every pixel's accepted samples are distinct and, but for pixels whose last work was
/// still out at the deadline, exactly the prefix 0..n of its sequence: rejected work went out again
/// with the same indices.
#[test]
fn faults_leave_every_sequence_a_prefix() {
    for faults in [
        FaultModel::parse("rf50").unwrap(),
        FaultModel::parse("tf50").unwrap(),
    ] {
        let (run, _) = run_method(Method::Amqs, faults);
        let mut holes = 0;
        for (p, ix) in run.indices.iter().enumerate() {
            let mut sorted = ix.clone();
            sorted.sort_unstable();
            sorted.dedup();
            assert_eq!(sorted.len(), ix.len(), "pixel {p} got a sample index twice");
            let prefix = sorted.iter().enumerate().all(|(k, &i)| i == k as u32);
            if !prefix {
                assert!(
                    run.unfinished[p],
                    "pixel {p} has a hole in its samples though its work came back: {sorted:?}"
                );
                holes += 1;
            }
        }
        assert!(
            holes < run.indices.len() / 10,
            "{faults:?}: {holes} pixels with holes"
        );
        assert!(!run.floor_broken, "{faults:?}: the floor was broken");
        let min = run.indices.iter().map(Vec::len).min().unwrap();
        assert!(
            min >= DEFAULT_FLOOR as usize,
            "{faults:?}: a pixel has {min} samples"
        );
    }
}

/// A resumed run goes on from the samples the store holds: the first jobs continue each pixel's
/// sequence where it stands.
#[test]
fn a_resumed_run_continues_each_pixel_from_the_store() {
    let v = Volume::new(8, 8, 2).unwrap();
    let recs = records(&v);
    {
        let mut r = recs.lock().unwrap();
        for (p, rec) in r.iter_mut().enumerate() {
            let c = 5 + (p % 3) as u32;
            *rec = Record {
                sum: [c as f32; 3],
                count: c,
                lum_sq: c as f32,
            };
        }
    }
    let state = SchedulerState {
        next_pass: vec![9],
        next_job_id: 40,
    };
    let mut s: Box<dyn Scheduler> = Box::new(Amqs::new(
        v.clone(),
        1,
        100.0,
        sizing(100.0, 1000.0),
        Some(&state),
    ));
    let source = recs.clone();
    s.use_estimates(Box::new(move || {
        let r = source.lock().unwrap();
        Ok(Estimates {
            count: r.iter().map(|r| r.count).collect(),
            variance: r
                .iter()
                .map(|r| r.variance(1).unwrap_or(f32::NAN))
                .collect(),
        })
    }));
    let job = s.next_job(0, 0.0).expect("a job");
    assert!(job.id >= 40, "job ids go on after the stored ones");
    let counts: HashMap<u64, u32> = (0..v.len()).map(|p| (p, 5 + (p % 3) as u32)).collect();
    let mut seen: HashMap<u64, u32> = HashMap::new();
    for (k, &p) in job.pixels.iter().enumerate() {
        let before = seen.entry(p).or_insert(0);
        assert_eq!(job.first_of(k), counts[&p] + *before, "pixel {p}");
        *before += job.spp;
    }
}

/// What a pixel of the sky-and-interior volumes below is.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Kind {
    /// Black sky: every sample 0 (σ = 0 exactly).
    Sky,
    /// Mean 1, σ = 1.
    Noisy,
    /// Mean 0.5, σ = [`CALM_SIGMA`].
    Calm,
    /// Black in its first `black_for` samples, then mean 2 and σ = 1: a dim pixel lit by paths its
    /// first samples missed. Its value is 2 (the limit of its mean).
    LateBright,
}

const CALM_SIGMA: f32 = 0.003;
const LATE_VALUE: f64 = 2.0;

/// A 32×32×4 animation whose left half is black sky (no variance at all) and whose right half is
/// interior, each pixel of the kind `interior(x, y)` says.
struct SkyAndInterior {
    volume: Volume,
    kinds: Vec<Kind>,
    black_for: u32,
}

impl SkyAndInterior {
    fn new(black_for: u32, interior: impl Fn(u64, u64) -> Kind) -> Self {
        let volume = Volume::new(32, 32, 4).unwrap();
        let kinds = (0..volume.len())
            .map(|p| {
                let (x, y) = (p % 32, p / 32 % 32);
                if x < 16 { Kind::Sky } else { interior(x, y) }
            })
            .collect();
        SkyAndInterior {
            volume,
            kinds,
            black_for,
        }
    }

    fn lum(&self, p: u64, i: u32) -> f32 {
        match self.kinds[p as usize] {
            Kind::Sky => 0.0,
            Kind::Noisy => sample(p, i, 1.0),
            Kind::Calm => sample(p, i, CALM_SIGMA) - 0.5,
            Kind::LateBright if i < self.black_for => 0.0,
            Kind::LateBright => 1.0 + sample(p, i, 1.0),
        }
    }

    fn run(&self, method: Method) -> Run {
        // 6500 samples/s for 40 s over 4096 pixels: ~64 spp a pixel, so the defensive share
        // (⌈mean visits / 8⌉ = 8) lies above the floor of 4.
        run_on(
            method,
            &self.volume,
            40.0,
            FaultModel::None,
            &|p, i| self.lum(p, i),
            1,
        )
    }

    fn of(&self, kind: Kind) -> impl Iterator<Item = usize> + '_ {
        (0..self.kinds.len()).filter(move |&p| self.kinds[p] == kind)
    }
}

/// The late-bright pixels' RMS error of their means against their value (2), and their fewest samples.
fn late_bright(scene: &SkyAndInterior, run: &Run) -> (f64, usize) {
    let recs = run.records.lock().unwrap();
    let (mut se, mut n, mut min) = (0.0, 0usize, usize::MAX);
    for p in scene.of(Kind::LateBright) {
        let r = &recs[p];
        let mean = r.sum[0] as f64 / r.count.max(1) as f64;
        se += (mean - LATE_VALUE).powi(2);
        n += 1;
        min = min.min(run.indices[p].len());
    }
    ((se / n as f64).sqrt(), min)
}

/// The checks both sky-and-interior cases make of AMQS, against MQS on the same volume and grid.
///
/// - Every pixel, sky included, ends with at least the defensive share: ⌈1/8 of the mean visits⌉, less
///   one visit (the last round may end before its walk reaches a pixel). Guards the defensive share:
///   without it the defensive case's sky and late-bright pixels stay at the floor of 4.
/// - The late-bright pixels are visited well past their black samples (at least twice as many), and
///   their RMS error is at most 1.25× what MQS's uniform samples leave them. Guards that a pixel whose
///   first samples agreed is not taken for converged: with the old prior (the median of all variances,
///   0 here: more than half the volume has none) the prior case's stay black at the defensive share
///   (8 spp, fewer than their 12 black samples), error 2; without the defensive share as well, at 4.
///
/// Measured (deterministic: the samples are a hash of pixel and index):
///
/// | amqs.rs | case | fewest spp (share 8) | late-bright fewest | their error vs MQS's |
/// |---|---|---|---|---|
/// | as built | prior | 28 | 97 | 0.250 vs 0.400 (0.63×) |
/// | as built | defensive | 8 | 76 | 0.192 vs 0.221 (0.87×) |
/// | old prior (median of all) | prior | 8 | 8 | 2.000 (5.0×): fails |
/// | old prior (median of all) | defensive | 8 | 76 | 0.87×: passes (the share reaches them) |
/// | no defensive share | prior | 28 | 97 | 0.63×: passes (the prior reaches them) |
/// | no defensive share | defensive | 4 | 4 | 2.000 (9.0×): fails |
/// | both, as before 5a58d90 | both | 4 | 4 | 2.000: both fail |
fn check_sky_and_interior(name: &str, scene: &SkyAndInterior) {
    let amqs = scene.run(Method::Amqs);
    let mqs = scene.run(Method::Mqs);
    let n = scene.kinds.len();
    let mean_visits = amqs.accepted as f64 / n as f64;
    let defensive = (mean_visits * 0.125).ceil() as usize;
    let fewest = amqs.indices.iter().map(Vec::len).min().unwrap();
    let (err, late_min) = late_bright(scene, &amqs);
    let (err_mqs, _) = late_bright(scene, &mqs);
    eprintln!(
        "{name}: AMQS mean {mean_visits:.1} spp (defensive share {defensive}), fewest {fewest}; \
         late-bright pixels: fewest {late_min} spp, RMS error {err:.4} (MQS {err_mqs:.4}, {:.2}×)",
        err / err_mqs
    );
    assert!(!amqs.floor_broken, "{name}: the floor was broken");
    // The defensive share only helps once it lies above the floor: the case must be sized for it.
    assert!(
        defensive > DEFAULT_FLOOR as usize + 2,
        "{name}: mean {mean_visits:.1} spp"
    );
    assert!(
        fewest + 1 >= defensive,
        "{name}: a pixel has {fewest} samples, the defensive share is {defensive} (mean {mean_visits:.1})"
    );
    assert!(
        late_min >= 2 * scene.black_for as usize,
        "{name}: a pixel black in its first {} samples got only {late_min}",
        scene.black_for
    );
    assert!(
        err <= 1.25 * err_mqs,
        "{name}: the late-bright pixels' RMS error is {err:.4}, MQS's {err_mqs:.4} ({:.2}×)",
        err / err_mqs
    );
}

/// Half the volume black sky (σ = 0), the other half noisy interior of which a quarter is black in
/// its first 12 samples (more than the defensive share, 8, so only the prior can reach them): at the
/// first read of the variances more than half of all are 0.
#[test]
fn a_zero_prior_cannot_starve_pixels_black_in_their_first_samples() {
    let scene = SkyAndInterior::new(12, |_, y| {
        if y % 4 == 0 {
            Kind::LateBright
        } else {
            Kind::Noisy
        }
    });
    check_sky_and_interior("prior", &scene);
}

/// Half the volume black sky, the interior mostly calm (σ = 0.003: the median of the non-zero
/// variances, the prior, is tiny), a sixteenth of the volume noisy (σ = 1, it takes the adaptive
/// rounds), and a sixteenth black in its first 6 samples: the prior's pull (2 results' weight of
/// 9e-6) would not bring them a visit before the deadline; the defensive share (8 visits) does, and
/// past their black samples their own variance takes over.
#[test]
fn the_defensive_share_reaches_pixels_a_small_prior_would_leave() {
    let scene = SkyAndInterior::new(6, |_, y| match y % 8 {
        0 => Kind::Noisy,
        4 => Kind::LateBright,
        _ => Kind::Calm,
    });
    check_sky_and_interior("defensive", &scene);
}

/// Visits of 2 samples (`--spp-per-pass 2`): the results are pairs, the estimate's results are
/// count / 2, a visit's first index is visits · 2. Every pixel's samples are the prefix 0..n with n
/// even, at least the floor of 4 visits (8 samples) each, the noisy half gets several times the calm
/// half's, and the error of the means falls below MQS's at the same samples. Measured: noisy 55.5 spp,
/// calm 8.0, 129 996 samples each, MSE of the means 0.64× MQS's (the bound 0.75).
#[test]
fn visits_of_two_samples_keep_the_floor_the_prefix_and_the_gain() {
    let (_, sigma) = two_halves();
    let (mqs, _) = run_method_spp(Method::Mqs, FaultModel::None, 2);
    let (amqs, _) = run_method_spp(Method::Amqs, FaultModel::None, 2);
    let noisy = mean_spp(&amqs, |p| p % 32 < 16);
    let calm = mean_spp(&amqs, |p| p % 32 >= 16);
    let (e_mqs, e_amqs) = (expected_mse(&mqs, &sigma), expected_mse(&amqs, &sigma));
    eprintln!(
        "spp 2: noisy {noisy:.1} calm {calm:.1}; samples {} vs {}; MSE {e_amqs:.3e} vs {e_mqs:.3e} ({:.2}×)",
        amqs.accepted,
        mqs.accepted,
        e_amqs / e_mqs
    );
    for (p, ix) in amqs.indices.iter().enumerate() {
        let mut sorted = ix.clone();
        sorted.sort_unstable();
        assert!(
            sorted.iter().enumerate().all(|(k, &i)| i == k as u32),
            "pixel {p}: its samples are not the prefix 0..n: {sorted:?}"
        );
        assert!(
            ix.len() % 2 == 0 && ix.len() >= 2 * DEFAULT_FLOOR as usize,
            "pixel {p} has {} samples",
            ix.len()
        );
    }
    assert!(
        !amqs.floor_broken,
        "a pixel got more than the floor before another had it"
    );
    assert!(
        noisy > 4.0 * calm,
        "noisy half {noisy:.1} spp, calm half {calm:.1} spp"
    );
    let ratio = amqs.accepted as f64 / mqs.accepted as f64;
    assert!(
        (0.97..1.03).contains(&ratio),
        "samples AMQS/MQS = {ratio:.3}"
    );
    assert!(
        e_amqs < 0.75 * e_mqs,
        "MSE of the means: AMQS {e_amqs:.3e}, MQS {e_mqs:.3e} ({:.2}×)",
        e_amqs / e_mqs
    );
}
