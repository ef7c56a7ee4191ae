//! The `uavnav` binary.

mod cli;

// Frames and Parquet pages are 100-200 KB buffers; glibc serves those with mmap/munmap and a
// page fault per page, which cost as much as PNG encoding. mimalloc reuses them.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> std::process::ExitCode {
    cli::run()
}
