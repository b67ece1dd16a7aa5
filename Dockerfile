# Builds vlink and runs its console server, listening on 0.0.0.0:8080 inside the container with
# its data in /data (mount a volume there to keep it). Add users with
#   docker run -i IMAGE user add NAME --role technician --data-dir /data   (password on stdin)
FROM rust:1-bookworm AS build
RUN apt-get update && apt-get install -y --no-install-recommends libopencv-dev clang libclang-dev && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin vlink

FROM debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends \
      libopencv-core406 libopencv-imgproc406 libopencv-imgcodecs406 libopencv-calib3d406 libopencv-videoio406 \
    && rm -rf /var/lib/apt/lists/*
COPY --from=build /src/target/release/vlink /usr/local/bin/vlink
COPY --from=build /src/assets /usr/share/vlink/assets
VOLUME /data
EXPOSE 8080
ENTRYPOINT ["vlink"]
CMD ["serve", "--addr", "0.0.0.0:8080", "--data-dir", "/data"]
