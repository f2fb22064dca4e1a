//! Episodes in the simulated cell: the scripted expert in the policy's action space
//! ([`expert`]), the cells it acts in ([`cell`], [`rtde_cell`]), demonstrations recorded from it
//! ([`episode`]) and closed-loop evaluation of the learned policy ([`eval`]).

pub mod cell;
pub mod dagger;
pub mod episode;
pub mod eval;
pub mod expert;
pub mod report;
pub mod rtde_cell;
