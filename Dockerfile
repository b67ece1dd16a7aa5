# Builds vlink and runs its console server, listening on 0.0.0.0:8080 inside the container with
# its data in /data (mount a volume there to keep it) and the web console built in. Add users with
#   docker run -i IMAGE user add NAME --role technician --data-dir /data   (password on stdin)
FROM rust:1-bookworm AS build
RUN apt-get update && apt-get install -y --no-install-recommends libopencv-dev clang libclang-dev && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin vlink

# The web console: npm packages by the lock file, then web/build.mjs into web/dist.
FROM node:20-bookworm-slim AS web
WORKDIR /src/web
COPY web/package.json web/package-lock.json ./
RUN npm ci --omit=dev --no-audit --no-fund
COPY web/build.mjs ./
COPY web/src ./src
RUN node build.mjs

FROM debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends \
      libopencv-core406 libopencv-imgproc406 libopencv-imgcodecs406 libopencv-calib3d406 libopencv-videoio406 \
    && rm -rf /var/lib/apt/lists/*
COPY --from=build /src/target/release/vlink /usr/local/bin/vlink
COPY --from=build /src/assets /usr/share/vlink/assets
COPY --from=web /src/web/dist /usr/share/vlink/web
ENV VLINK_WEB_DIR=/usr/share/vlink/web
VOLUME /data
EXPOSE 8080
ENTRYPOINT ["vlink"]
CMD ["serve", "--addr", "0.0.0.0:8080", "--data-dir", "/data"]
