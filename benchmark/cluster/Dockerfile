# The image of k8s-job.yaml: this repository built on Debian 12, with the default map and
# weights fetched by setup (checksum-verified). Build from the repository root:
#   docker build -f benchmark/cluster/Dockerfile -t uavnav:latest .
FROM rust:1-bookworm
COPY . /uavnav
WORKDIR /uavnav
RUN bash scripts/setup.sh && cargo build --release --locked
