//! Motion-controller buses for the servo bridge: leg kinematics, the Dynamixel 2.0,
//! CANopen CiA 402 and MIT motor protocols, CAN transports (SocketCAN, in-memory, candump
//! logging and replay), bus budgets, the bus masters and the hardware description file.
//! The device emulators are a crate of their own (`wavecrab-emulator`).
//!
//! No iceoryx2 here: the bridge's backends combine these pieces; everything a control cycle
//! calls is allocation-free.

pub mod budget;
pub mod can;
pub mod canopen;
pub mod dynamixel;
pub mod fault;
pub mod hardware;
pub mod kinematics;
pub mod master;
pub mod mit;
pub mod serial;
pub mod slcan;
