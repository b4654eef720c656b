#!/usr/bin/env bash
# The main job on a fresh machine: install, build, make the synthetic world, train the `small`
# preset on the CPU, then stream the held-out subject through the process pipeline, recording
# every topic and writing the report.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
cargo build --release
./target/release/mmsim quickstart --preset small
./target/release/mmsim up pipeline.toml --clips 32 --record runs/demo.mcap --report reports/demo
echo "report: reports/demo/report.md   recording: runs/demo.mcap"
