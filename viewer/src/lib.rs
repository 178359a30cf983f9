//! The live viewer (binary `gridlight-viewer`): an egui/eframe window that follows a run through the
//! master's monitor service (`gridlight-proto`) or opens finished outputs, with a frame scrubber, exposure,
//! tonemapping, spp heatmaps and per-frame error plots.
//!
//! The viewer issue fills it. It depends only on `gridlight-proto`, never on the renderer or the master.
