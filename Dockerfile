# Builds the vlink binary and runs it. Until the console server lands (issue 4) the container
# runs the paper's scenario; then it will run `vlink serve` on 0.0.0.0.
FROM rust:1-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin vlink

FROM debian:bookworm-slim
COPY --from=build /src/target/release/vlink /usr/local/bin/vlink
COPY --from=build /src/assets /usr/share/vlink/assets
ENTRYPOINT ["vlink"]
CMD ["demo"]
