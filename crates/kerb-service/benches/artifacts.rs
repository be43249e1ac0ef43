//! Streaming: upload and download a 700 MB file (the size of a full replay file) through the
//! artifact store, local directory and S3 (moto's server, when installed), and report the
//! process's peak resident memory (VmHWM) before and after each, and the throughput.
//!
//! cargo bench -p kerb-service --features testing --bench artifacts

use kerb_service::artifacts::Artifacts;
use kerb_service::testing::S3Server;
use std::io::Write;
use std::time::Instant;

const BYTES: usize = 700 * 1024 * 1024;

/// Peak resident memory so far, MiB.
fn peak_mib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

async fn measure(
    name: &str,
    artifacts: &Artifacts,
    file: &std::path::Path,
    back: &std::path::Path,
) {
    let before = peak_mib();
    let t = Instant::now();
    artifacts
        .upload(file, "bench/replay.bin")
        .await
        .expect("upload");
    let up = t.elapsed().as_secs_f64();
    let after_up = peak_mib();
    let t = Instant::now();
    artifacts
        .download("bench/replay.bin", back)
        .await
        .expect("download");
    let down = t.elapsed().as_secs_f64();
    let after_down = peak_mib();
    let mb = BYTES as f64 / 1e6;
    println!(
        "{name:6} upload {:6.1} MB/s, download {:6.1} MB/s; peak RSS MiB: {before:.0} before, {after_up:.0} after upload, {after_down:.0} after download",
        mb / up,
        mb / down
    );
    artifacts.delete("bench/replay.bin").await.expect("delete");
}

fn main() {
    // The S3 server first, and its AWS variables set before any other thread exists (the
    // store reads them from the environment).
    let s3 = S3Server::start("artifacts bench");
    if let Some(s3) = &s3 {
        for (key, value) in s3.env() {
            // SAFETY: no other thread exists yet, so none reads the environment meanwhile.
            unsafe { std::env::set_var(key, value) };
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("replay.bin");
    {
        let mut out = std::io::BufWriter::new(std::fs::File::create(&file).unwrap());
        let block: Vec<u8> = (0..1024 * 1024).map(|i| (i % 251) as u8).collect();
        for _ in 0..BYTES / block.len() {
            out.write_all(&block).unwrap();
        }
    }
    let back = dir.path().join("back.bin");
    println!(
        "file: {} MiB; peak RSS after writing it {:.0} MiB",
        BYTES >> 20,
        peak_mib()
    );
    let runtime = tokio::runtime::Runtime::new().unwrap();
    runtime.block_on(async {
        let local = Artifacts::open(dir.path().join("store").to_str().unwrap()).unwrap();
        measure("local", &local, &file, &back).await;
        if let Some(s3) = &s3 {
            let remote = Artifacts::open(&s3.url("bench")).unwrap();
            measure("s3", &remote, &file, &back).await;
        }
    });
}
