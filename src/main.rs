// The up-to-date check allocates many small values; mimalloc measured ~1.3x faster there than
// glibc's allocator (see benches/up_to_date.rs).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() {
    let code = pipeline::cli::main_with(fluoro_stages::registry(), std::env::args_os());
    pipeline::exit::now(code)
}
