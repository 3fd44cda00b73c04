//! # OSIS — open-set LiDAR instance segmentation
//!
//! An implementation of Wong et al., "Identifying Unknown Instances for Autonomous Driving"
//! (CoRL 2019) on [candle]: every point of a LiDAR sweep is assigned a known class (vehicle,
//! pedestrian, ...), a stuff class (road), or *unknown*, and unknown points are grouped into
//! instances, so that objects never seen in training are still found.
//!
//! ```no_run
//! use std::sync::Arc;
//! use osis::{Model, Session};
//!
//! let model = Arc::new(Model::load("models/osis-default.safetensors")?);
//! let mut session = Session::new(model.clone()); // one per LiDAR; the model is shared
//! let cloud = osis::io::read_kitti_bin("000008.bin")?;
//! session.push_sweep(&cloud.data, cloud.stride, 0, None)?;
//! let seg = session.segment()?;
//! for inst in &seg.instances {
//!     let name = model.class_name(inst.class_id).unwrap();
//!     println!("#{} {name}: {} points", inst.id, inst.num_points);
//! }
//! # Ok::<(), osis::Error>(())
//! ```
//!
//! The modules follow the data flow: [`sweep`] (history and ego-motion) → [`bev`] (reversed
//! trilinear voxelization) → [`network`] (backbone, detection head, embedding head) →
//! [`decode`] (anchors, NMS, prototypes, point embeddings) → [`associate`] (eq. 1 against the
//! prototypes and U) → [`cluster`] (DBSCAN over eq. 2) → [`attach`] (noise points join the
//! nearest cluster) → [`fragments`] (known things that are parts of unknown objects join them;
//! both search on [`neighbours`]) → [`result`]. [`config`] holds the one
//! model description, which [`weights`] stores inside the safetensors file; [`engine`] runs the
//! stages in order.
//!
//! [candle]: https://github.com/huggingface/candle

pub mod config;
pub mod dataset;
pub mod error;
pub mod io;
pub mod rng;
pub mod weights;

pub mod sweep;

pub mod bev;
pub mod interp;
mod lanes;

pub mod network;

pub mod decode;
mod hwc;

pub mod associate;
pub mod ground;

pub mod attach;
pub mod cluster;
pub mod fragments;
pub mod neighbours;

pub mod result;

pub mod engine;

pub mod capi;

pub use cluster::{dbscan, Dbscan};
pub use config::{ClassInfo, ClassKind, InferenceConfig, ModelConfig};
pub use engine::{Model, NetworkOutputs, Session};
pub use error::{Error, Result};
pub use result::{Box3, Instance, Segmentation, Timings, CLASS_IGNORED, CLASS_UNKNOWN};
pub use sweep::{Pose, PushReport};
pub use weights::Weights;

/// The crate version, as in Cargo.toml.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
