//! robohitch's learned policy: its action space ([`action_space`]) — shared by the inference
//! process, the demonstration recorder and the live expert — and the exported ONNX model run with
//! ONNX Runtime ([`model`]).

pub mod action_space;
pub mod model;
pub mod overlay;

pub use action_space::{ActionSpace, ActionSpaceError, Camera, Cell, PolicyAction};
pub use model::{Decision, DecideError, Inference, ModelError, Observation, PolicyModel};
