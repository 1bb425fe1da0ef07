# surfpath: one service per process. The one map of the processes: `surfpath up` runs it
# on this machine under supervisord; `docker compose up` runs it on a workcell PC.
# Every service reads the same configuration (SURFPATH_CONFIG, SURFPATH__SECTION__KEY).
name: surfpath

x-service: &service
  build: .
  image: surfpath:latest
  network_mode: host          # Zenoh meets on tcp/127.0.0.1:7447 of the host
  restart: on-failure
  stop_grace_period: 4s
  environment: &environment
    SURFPATH_CONFIG: ${SURFPATH_CONFIG:-}
    PYTHONUNBUFFERED: "1"
    OPENBLAS_NUM_THREADS: "1"   # spinning BLAS threads slowed the services' numpy 5x
    MALLOC_ARENA_MAX: "2"       # one glibc heap per thread kept each thread's peak resident
  volumes:
    - ./recordings:/app/recordings

services:
  router:
    <<: *service
    command: ["python", "-m", "services.router"]
    restart: always

  camera:
    <<: *service
    command: ["python", "-m", "services.camera"]
    depends_on:
      router: { condition: service_started }
    devices:
      - /dev/bus/usb:/dev/bus/usb   # a RealSense, when camera.backend = "realsense"

  motion:
    <<: *service
    command: ["python", "-m", "services.motion"]
    depends_on:
      router: { condition: service_started }

  sampler:
    <<: *service
    command: ["python", "-m", "services.sampler"]
    depends_on:
      router: { condition: service_started }
      camera: { condition: service_started }

  profiler:
    <<: *service
    command: ["python", "-m", "services.profiler"]
    depends_on:
      router: { condition: service_started }
      sampler: { condition: service_started }

  targets:
    <<: *service
    command: ["python", "-m", "services.targets"]
    depends_on:
      router: { condition: service_started }
      profiler: { condition: service_started }

  recorder:
    <<: *service
    command: ["python", "-m", "services.recorder"]
    depends_on:
      router: { condition: service_started }

  viewer:
    <<: *service
    command: ["python", "-m", "services.viewer", "--connect"]  # to a running Rerun viewer
    depends_on:
      router: { condition: service_started }
    profiles: ["viewer"]        # started on request: surfpath up --viewer

  session:
    <<: *service
    command: ["python", "-m", "services.session"]
    depends_on:
      router: { condition: service_started }
      camera: { condition: service_started }
      motion: { condition: service_started }
      sampler: { condition: service_started }
      profiler: { condition: service_started }
      targets: { condition: service_started }
      recorder: { condition: service_started }
