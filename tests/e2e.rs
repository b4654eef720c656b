//! End-to-end tests: the real `mmsim` binary, real processes, real iceoryx2 shared memory, real
//! files. One module per area; each test runs under its own iceoryx2 prefix and run directory.

mod util;

mod bench;
mod data;
mod pipeline;
mod runtime;
