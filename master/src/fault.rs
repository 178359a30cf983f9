//! Fault models of the paper: results rejected on arrival with a fixed probability (RF) or with one
//! probability in the first half of the deadline and another in the second (TF), drawn from a seeded
//! Mersenne Twister so a run's faults are reproducible.

use rand_mt::Mt;
use serde::{Deserialize, Serialize};

/// Which results are rejected.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum FaultModel {
    /// No faults.
    None,
    /// Rejected with probability `p`.
    Random { p: f64 },
    /// Rejected with probability `first` before half the deadline and `second` after it.
    TimeVarying { first: f64, second: f64 },
}

impl FaultModel {
    /// `nf`, `rf25`, `rf50`, `tf50` (25 % then 75 %), or `rfNN` / `tfAA-BB` for other rates.
    pub fn parse(s: &str) -> Result<FaultModel, String> {
        let pct = |t: &str| -> Result<f64, String> {
            let v: f64 = t
                .parse()
                .map_err(|_| format!("'{s}': '{t}' is not a percentage"))?;
            if !(0.0..=100.0).contains(&v) {
                return Err(format!("'{s}': {v} % is not between 0 and 100"));
            }
            Ok(v / 100.0)
        };
        let l = s.to_ascii_lowercase();
        match l.as_str() {
            "nf" => Ok(FaultModel::None),
            "tf50" => Ok(FaultModel::TimeVarying {
                first: 0.25,
                second: 0.75,
            }),
            _ if l.starts_with("rf") => Ok(FaultModel::Random { p: pct(&l[2..])? }),
            _ if l.starts_with("tf") && l.contains('-') => {
                let (a, b) = l[2..].split_once('-').unwrap();
                Ok(FaultModel::TimeVarying {
                    first: pct(a)?,
                    second: pct(b)?,
                })
            }
            _ => Err(format!(
                "unknown fault model '{s}' (nf, rf25, rf50, tf50, rfNN, tfAA-BB)"
            )),
        }
    }

    pub fn label(&self) -> String {
        match *self {
            FaultModel::None => "nf".into(),
            FaultModel::Random { p } => format!("rf{}", (p * 100.0).round()),
            FaultModel::TimeVarying { first, second } if first == 0.25 && second == 0.75 => {
                "tf50".into()
            }
            FaultModel::TimeVarying { first, second } => {
                format!("tf{}-{}", (first * 100.0).round(), (second * 100.0).round())
            }
        }
    }

    /// Rejection probability at time `t` of a run with deadline `deadline`.
    /// The rate averaged over the deadline: the expected rejected fraction of a steady grid's results.
    pub fn mean_rate(&self) -> f64 {
        match *self {
            FaultModel::None => 0.0,
            FaultModel::Random { p } => p,
            FaultModel::TimeVarying { first, second } => 0.5 * (first + second),
        }
    }

    pub fn rate(&self, t: f64, deadline: f64) -> f64 {
        match *self {
            FaultModel::None => 0.0,
            FaultModel::Random { p } => p,
            FaultModel::TimeVarying { first, second } => {
                if t < deadline * 0.5 {
                    first
                } else {
                    second
                }
            }
        }
    }
}

/// Draws rejections for arriving results.
#[derive(Debug)]
pub struct FaultInjector {
    model: FaultModel,
    /// MT19937, as in the paper.
    rng: Mt,
}

impl FaultInjector {
    pub fn new(model: FaultModel, seed: u64) -> Self {
        FaultInjector {
            model,
            rng: Mt::new(seed as u32 ^ (seed >> 32) as u32),
        }
    }

    pub fn model(&self) -> FaultModel {
        self.model
    }

    /// Whether the result arriving at `t` is rejected.
    pub fn reject(&mut self, t: f64, deadline: f64) -> bool {
        let p = self.model.rate(t, deadline);
        if p <= 0.0 {
            return false;
        }
        let u = self.rng.next_u32() as f64 * (1.0 / 4_294_967_296.0);
        u < p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_papers_models() {
        assert_eq!(FaultModel::parse("nf").unwrap(), FaultModel::None);
        assert_eq!(
            FaultModel::parse("RF25").unwrap(),
            FaultModel::Random { p: 0.25 }
        );
        assert_eq!(
            FaultModel::parse("tf50").unwrap(),
            FaultModel::TimeVarying {
                first: 0.25,
                second: 0.75
            }
        );
        assert!(FaultModel::parse("rf150").is_err());
        assert!(FaultModel::parse("sometimes").is_err());
        assert_eq!(FaultModel::parse("tf50").unwrap().label(), "tf50");
    }

    /// TF50 rejects 25 % in the first half and 75 % in the second: with n = 20 000 draws per half the
    /// standard deviation of the rate is ≤ 0.0031, so ±0.015 is a ~5σ bound.
    #[test]
    fn tf50_rates_by_half() {
        let mut f = FaultInjector::new(FaultModel::parse("tf50").unwrap(), 42);
        let n = 20_000;
        let first = (0..n)
            .filter(|i| f.reject(*i as f64 / n as f64 * 49.9, 100.0))
            .count() as f64
            / n as f64;
        let second = (0..n)
            .filter(|i| f.reject(50.0 + *i as f64 / n as f64 * 49.9, 100.0))
            .count() as f64
            / n as f64;
        assert!((first - 0.25).abs() < 0.015, "first half {first}");
        assert!((second - 0.75).abs() < 0.015, "second half {second}");
        // Same seed, same draws.
        let mut a = FaultInjector::new(FaultModel::Random { p: 0.5 }, 7);
        let mut b = FaultInjector::new(FaultModel::Random { p: 0.5 }, 7);
        assert!((0..1000).all(|_| a.reject(1.0, 2.0) == b.reject(1.0, 2.0)));
    }
}
