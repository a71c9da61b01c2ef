# The labeling app in production: `conedata serve` (gunicorn), configured by environment.
#   docker build -t conedata .
#   conedata users add NAME --role labeler --users config/users.json     # on the host
#   docker run -p 8000:8000 --user "$(id -u):$(id -g)" -v "$PWD/config:/config" \
#     -e CONEDATA_STORE=s3://bucket/prefix -e AWS_ENDPOINT_URL=... \
#     -e AWS_ACCESS_KEY_ID=... -e AWS_SECRET_ACCESS_KEY=... conedata
# --user runs the server as the owner of config/, so it can read users.json (mode 0600) and
# keep its secret key, session generations and failed logins beside it. A folder store is a
# second volume: -v "$PWD/data:/data" (and CONEDATA_STORE left at /data).
# Start-up problems (no or unreadable users file, CONEDATA_NO_AUTH off loopback, a weak
# CONEDATA_SECRET_KEY) are one line on stderr and exit code 2.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    CONEDATA_STORE=/data \
    CONEDATA_USERS=/config/users.json \
    CONEDATA_SECRET_FILE=/config/secret_key \
    CONEDATA_HOST=0.0.0.0 \
    CONEDATA_PORT=8000

WORKDIR /app
COPY pyproject.toml README.md LICENSE cli.py ./
COPY conedata ./conedata
COPY app ./app
RUN pip install . \
    && useradd --create-home --uid 10001 conedata \
    && mkdir -p /data /config && chown conedata /data /config

USER conedata
EXPOSE 8000
VOLUME ["/data", "/config"]
# Several workers share one store safely: every save and claim is a conditional write.
CMD ["conedata", "serve", "--workers", "2", "--access-log"]
