//! The keys a run is made with and the store header keeps — plain data, below the decisions and the
//! files: which scheduler ([`Method`]), what becomes of lost work ([`LostWork`]), how the outputs fill
//! pixels without samples ([`Reconstruction`]), and the schedulers' persisted progress
//! ([`SchedulerState`]).

use serde::{Deserialize, Serialize};

/// Which scheduler a run uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
pub enum Method {
    Mqs,
    Etpf,
    /// Adaptive MQS: the same walks, each pass only where the estimated error is.
    Amqs,
}

impl Method {
    pub fn label(&self) -> &'static str {
        match self {
            Method::Mqs => "mqs",
            Method::Etpf => "etpf",
            Method::Amqs => "amqs",
        }
    }

    pub fn parse(s: &str) -> Result<Method, String> {
        match s {
            "mqs" => Ok(Method::Mqs),
            "etpf" => Ok(Method::Etpf),
            "amqs" => Ok(Method::Amqs),
            m => Err(format!("unknown method '{m}' (mqs, amqs or etpf)")),
        }
    }
}

/// What a scheduler does with work whose result was rejected or never came back.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum LostWork {
    /// Hand the same pixels and sample indices out again before new work ([`crate::sched::Redo`]): no pixel's
    /// sample indices get holes.
    #[default]
    Reissue,
    /// The paper's MQS: forget it; later passes cover its pixels, whose sample indices keep the hole.
    Discard,
}

impl LostWork {
    pub fn label(&self) -> &'static str {
        match self {
            LostWork::Reissue => "reissue",
            LostWork::Discard => "discard",
        }
    }

    pub fn parse(s: &str) -> Result<LostWork, String> {
        match s {
            "reissue" => Ok(LostWork::Reissue),
            "discard" => Ok(LostWork::Discard),
            x => Err(format!(
                "unknown lost-work policy '{x}' (reissue or discard)"
            )),
        }
    }
}

/// Persisted scheduler progress. On resume every walk restarts at a pass that was never begun, so the
/// samples of an interrupted pass are simply missing for some pixels — never counted twice.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SchedulerState {
    /// The next pass that no job has been issued from (per frame for ETPF; one entry for MQS).
    pub next_pass: Vec<u64>,
    pub next_job_id: u64,
}

/// How the outputs fill pixels that received no sample ([`crate::recon`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
pub enum Reconstruction {
    /// Nearest sampled pixel of the same frame (8-connected distance): the paper's.
    Nearest,
    /// The same pixel in the previous/next frame when sampled there, else the nearest in the frame.
    #[default]
    SpatioTemporal,
}

impl Reconstruction {
    /// The name `--reconstruction` takes and `summary.json` reports.
    pub fn label(&self) -> &'static str {
        match self {
            Reconstruction::Nearest => "nearest",
            Reconstruction::SpatioTemporal => "spatio-temporal",
        }
    }

    pub fn parse(s: &str) -> Result<Reconstruction, String> {
        match s {
            "nearest" => Ok(Reconstruction::Nearest),
            "spatio-temporal" => Ok(Reconstruction::SpatioTemporal),
            _ => Err(format!(
                "unknown reconstruction '{s}' (nearest or spatio-temporal)"
            )),
        }
    }
}
