//! fastrlap-controller: the 10 Hz loop on the car. The practising state machine, the reward
//! and the checkpoints are plain library code (`practice`, `checkpoints`) that in-process
//! experiments share; `service` wires them to the bus and the actor.

pub mod checkpoints;
pub mod practice;
pub mod service;
