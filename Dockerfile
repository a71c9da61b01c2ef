# The labeling app in production: gunicorn serving app:create_app(), configured by environment.
#   docker build -t conedata .
#   docker run -p 8000:8000 -e CONEDATA_STORE=s3://bucket/prefix -e AWS_ENDPOINT_URL=... \
#     -e CONEDATA_USERS=/config/users.json -e CONEDATA_SECRET_KEY=... -v $PWD/config:/config conedata
# Make the users file with `conedata users add NAME --role labeler --users config/users.json`.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    CONEDATA_STORE=/data \
    CONEDATA_SECRET_FILE=/config/secret_key

WORKDIR /app
COPY pyproject.toml README.md cli.py ./
COPY conedata ./conedata
COPY app ./app
RUN pip install . \
    && useradd --create-home --uid 10001 conedata \
    && mkdir -p /data /config && chown conedata /data /config

USER conedata
EXPOSE 8000
VOLUME ["/data", "/config"]
# Several workers share one store safely: every save and claim is a conditional write.
CMD ["gunicorn", "--bind", "0.0.0.0:8000", "--workers", "2", "--worker-class", "app.serve.Worker", \
     "--threads", "8", "--timeout", "60", "--access-logfile", "-", "app:create_app()"]
