//! Throughput of the store's write path (blake3 + atomic write with fsync) against blake3
//! hashing alone in the same run. `cargo bench --bench store_write`.

use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let size = 256 << 20;
    let data: Vec<u8> = (0..size).map(|i| ((i * 2654435761usize) >> 13) as u8).collect();
    let hash_only = median(
        (0..5)
            .map(|_| {
                let start = Instant::now();
                std::hint::black_box(blake3::hash(&data));
                start.elapsed().as_secs_f64()
            })
            .collect(),
    );
    let dir = tempfile::tempdir().unwrap();
    let store = pipeline_cache::Store::open(dir.path()).unwrap();
    let write = median(
        (0..5u8)
            .map(|round| {
                let mut variant = data.clone();
                variant[0] = round; // a new object each round, so nothing is deduplicated
                let start = Instant::now();
                store.put_blob(&variant).unwrap();
                start.elapsed().as_secs_f64()
            })
            .collect(),
    );
    let gb = size as f64 / 1e9;
    println!("blake3 hash only:          {:.2} GB/s", gb / hash_only);
    println!("store put_blob (hash+fsync): {:.2} GB/s  ({:.1}x the hash-only time)", gb / write, write / hash_only);
}
