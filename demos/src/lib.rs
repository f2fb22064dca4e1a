//! Scripted expert demonstrations in the simulated cell (issue 6): an expert in the policy's
//! action space ([`expert`]), the cells it acts in ([`cell`]).

pub mod cell;
pub mod episode;
pub mod expert;
pub mod report;
pub mod rtde_cell;
