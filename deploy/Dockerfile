# zformation: one image for every role (router, world, robot, recorder).
#
#   docker build -f deploy/Dockerfile -t zformation .      # from the repository root
#   docker run --rm zformation sim /configs/paper_fig5.toml --out /data/run.mcap
#
# The build context is the repository root (deploy/Dockerfile.dockerignore keeps it small).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# The dependencies first, in a layer of their own (read from pyproject.toml): a change of
# the sources then rebuilds the layers below only, in seconds.
COPY pyproject.toml /src/pyproject.toml
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('/src/pyproject.toml', 'rb'))['project']['dependencies']))" \
        > /tmp/requirements.txt \
 && pip install -r /tmp/requirements.txt \
 && rm /tmp/requirements.txt

COPY . /src
RUN pip install --no-deps /src \
 && mkdir -p /configs /data /etc/zformation/zenoh /etc/zformation/tls \
 && cp -r /src/configs/. /configs/ \
 && cp -r /src/deploy/zenoh/. /etc/zformation/zenoh/ \
 && rm -rf /src \
 && useradd --system --uid 10001 --home-dir /data --shell /usr/sbin/nologin zformation \
 && chown zformation /data

# /data belongs to the zformation user, so a named volume mounted there starts writable.
USER zformation
WORKDIR /data
EXPOSE 7447

ENTRYPOINT ["zformation"]
CMD ["--help"]
