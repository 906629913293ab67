//! The `ccl` binary: parses the command line and runs it (the commands live in `ccl::cli`).

use clap::Parser;

fn main() -> std::process::ExitCode {
    ccl::allocator::keep_freed_memory();
    ccl::backend::gemm_on_calling_threads();
    let cli = ccl::cli::Cli::parse();
    match ccl::backend::run_on_pool(|| cli.run()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            let causes: Vec<String> = e.chain().map(|c| c.to_string()).collect();
            eprintln!("error: {}", causes.join(": "));
            std::process::ExitCode::FAILURE
        }
    }
}

/// Tensors of hundreds of megabytes are allocated and freed at a high rate; see
/// [`ccl::allocator`].
#[global_allocator]
static ALLOCATOR: ccl::allocator::MiMalloc = ccl::allocator::MiMalloc;
