# The image compose.yaml builds for a workcell PC: all services, one image.
FROM python:3.11-slim-bookworm
RUN apt-get update \
 && apt-get install -y --no-install-recommends libusb-1.0-0 libgl1 libegl1 libgomp1 libx11-6 libudev1 \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml constraints.txt README.md ./
COPY common ./common
COPY services ./services
COPY benchmarks ./benchmarks
COPY surfpath.toml ./
RUN pip install --no-cache-dir -c constraints.txt ".[realsense]" \
 || pip install --no-cache-dir -c constraints.txt .
ENV PYTHONUNBUFFERED=1
CMD ["surfpath", "--help"]
