//! Generates the gRPC code from `proto/gridlight.proto` with protox (a pure-Rust protobuf compiler), so
//! building needs no `protoc`.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=proto/gridlight.proto");
    let fds = protox::compile(["gridlight.proto"], ["proto"])?;
    tonic_prost_build::configure()
        // Result payloads and scene chunks stay reference-counted buffers: no copy on decode.
        .bytes(".")
        .compile_fds(fds)?;
    Ok(())
}
