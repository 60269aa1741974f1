# The latentdrive image: one binary for every role (replay, learner, actor, monitor, train),
# with Mesa's software Vulkan so that actors render on hosts without a GPU.
#
# The binary is built on the host (`cargo build --release --bin latentdrive`) and copied from
# docker/bin/: docker/build.sh does both. Build context: the repository root.
FROM debian:bookworm-slim

RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
      ca-certificates libvulkan1 mesa-vulkan-drivers \
 && rm -rf /var/lib/apt/lists/*

COPY docker/bin/latentdrive /usr/local/bin/latentdrive
COPY config /opt/latentdrive/config
COPY models /opt/latentdrive/models

WORKDIR /opt/latentdrive
# Run folders (metrics, checkpoints, replay snapshots) belong on a volume.
VOLUME ["/runs"]
ENTRYPOINT ["latentdrive"]
CMD ["--help"]
