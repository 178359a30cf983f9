//! The master: it decides which pixels of the animation volume each job refines and keeps every result.
//!
//! It will hold the 3-D Sobol volume and its passes, the MQS and ETPF schedulers, the fault models, the
//! memory-mapped sample store, reconstruction of missing pixels and the outputs (EXR, PNG, summary). The
//! master-core issue fills it; it never depends on the renderer nor on egui.
