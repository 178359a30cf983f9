//! The live viewer (binary `gridlight-viewer`): an egui/eframe window that follows a run through the
//! master's monitor service (`gridlight-proto`) or opens finished outputs, with a frame scrubber, exposure,
//! tonemapping, spp heatmaps and per-frame error plots.
//!
//! It talks to the master only through `gridlight-proto` and reads frame files through
//! `gridlight-frames`; it never depends on the renderer or the master.
//!
//! - [`view`]: what is shown, as functions of the data and testable without a window — tonemapping
//!   ([`view::tonemap`]), the spp heatmap ([`view::SppScale`]), a frame's count-vs-spp histogram
//!   ([`view::spp_histogram`]) and the frame scrubber ([`view::Timeline`]).
//! - [`outputs::Outputs`]: a finished run's `summary.json` and `frame_NNNN.exr` (`--open DIR`).
//! - [`frame`]: the monitor's frames decoded for display, request sizes, |error| and RMSE against a
//!   reference.
//! - [`live::Live`]: a live run through the monitor service, on a background thread with bounded
//!   channels, reconnecting when the connection is lost.
//!
//! - [`app::ViewerApp`]: the eframe window (toolbar, image, timeline, panels) over those parts;
//!   [`files::Files`] reads frame files and sweeps RMSE on a named thread beside it.

pub mod app;
pub mod files;
pub mod frame;
pub mod live;
pub mod outputs;
pub mod view;
