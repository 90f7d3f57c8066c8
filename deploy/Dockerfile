# SwingSafe: one image for every service (docker-compose.yml runs it once per service).
#
#   docker build -f deploy/Dockerfile -t swingsafe .
#   docker run --rm swingsafe config --defaults
#
# The entry point is `swingsafe` (through services.lab.entry, which only loads the
# lab secret from SWINGSAFE_LAB_SECRET_FILE when that is set, then execs swingsafe).
FROM python:3.11-slim

# openssl: `python -m services.lab.provision` makes the lab CA and router certificate.
# libgl1/libglib2.0-0: pybullet's runtime needs (the simulated rig, no display).
RUN apt-get update \
 && apt-get install -y --no-install-recommends openssl libgl1 libglib2.0-0 \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/swingsafe
COPY pyproject.toml README.md ./
COPY services ./services
COPY schemas ./schemas
COPY web ./web
COPY bench ./bench
COPY deploy ./deploy
COPY recordings ./recordings
# services.common.jit compiles the numba kernels once, into the image (the services then only load them)
RUN pip install --no-cache-dir . \
 && python -m services.common.jit \
 && useradd --create-home --uid 1000 swingsafe \
 && chown -R swingsafe:swingsafe "$(python -c 'import sys; print(sys.prefix)')/var/swingsafe-numba" \
 && mkdir -p /recordings /etc/swingsafe/secrets \
 && chown swingsafe:swingsafe /recordings /etc/swingsafe/secrets

USER swingsafe
ENV PYTHONUNBUFFERED=1
VOLUME ["/recordings"]
# the dashboard (only the dashboard container publishes it; put it behind the proxy, deploy/README.md)
EXPOSE 8080
ENTRYPOINT ["python", "-m", "services.lab.entry"]
CMD ["--help"]
