# A zenoh router: zenohd of the project's zenoh version, with the REST plugin's library beside
# it (zenohd looks for plugins in its own folder). Both are built by docker/zenohd/build.sh.
# Build context: the repository root.
FROM debian:bookworm-slim

COPY docker/bin/zenohd /usr/local/bin/zenohd
COPY docker/bin/libzenoh_plugin_rest.so /usr/local/bin/libzenoh_plugin_rest.so
COPY docker/zenoh/router.json5 /etc/zenoh/router.json5
COPY docker/zenoh/credentials.txt /etc/zenoh/credentials.txt

# 7447: zenoh (tcp); 8000: the REST plugin.
EXPOSE 7447 8000
ENTRYPOINT ["zenohd"]
CMD ["-c", "/etc/zenoh/router.json5"]
