# SwingSafe lab on one Docker host: a zenohd router with TLS, user/password and an ACL,
# one container per service from one image (deploy/Dockerfile), the dashboard behind
# a TLS + basic-auth proxy, and a volume for the recordings.
#
#   docker compose build
#   docker compose up -d            # first start provisions the secrets volume
#   docker compose run --rm --entrypoint cat provision /etc/swingsafe/secrets/proxy-password
#   docker compose run --rm --entrypoint cat provision /etc/swingsafe/secrets/passcode
#   open https://localhost:8443     (user "lab", the proxy password; the passcode to steer)
#
# Across machines see deploy/README.md: the same commands, pointed at the router's address.
name: swingsafe

x-swingsafe: &swingsafe
  image: swingsafe:latest
  restart: unless-stopped
  init: true                       # a real PID 1: signals reach the service, zombies are reaped
  stop_signal: SIGTERM
  stop_grace_period: 5s            # services stop within 3 s; the recorder finalises its file
  depends_on:
    provision:
      condition: service_completed_successfully
    router:
      condition: service_healthy
  # least privilege: every container mounts its own secrets volume (provision --split fills them) and
  # its own state volume (request counters, audit.jsonl); see deploy/SECURITY.md, "What each secret opens"
  networks: [lab]

services:
  # one-shot: CA, router certificate, passwords, lab secret, passcode (kept if already there)
  provision:
    image: swingsafe:latest
    build:
      context: .
      dockerfile: deploy/Dockerfile
    entrypoint: ["python", "-m", "services.lab.provision"]
    command: ["/etc/swingsafe/secrets", "--keep-existing", "--hosts", "router,localhost,127.0.0.1",
              "--dashboard-hosts", "localhost,127.0.0.1", "--split", "/out"]
    restart: "no"
    volumes:
      - secrets:/etc/swingsafe/secrets    # everything, the CA key too: mounted here and nowhere else
      - secrets-router:/out/router
      - secrets-acquisition:/out/acquisition
      - secrets-estimation:/out/estimation
      - secrets-prediction:/out/prediction
      - secrets-planning:/out/planning
      - secrets-recorder:/out/recorder
      - secrets-dashboard:/out/dashboard
      - secrets-proxy:/out/proxy
    networks: [lab]

  router:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    depends_on:
      provision:
        condition: service_completed_successfully
    command: ["-c", "/etc/swingsafe/secrets/zenoh-lab-router.json5"]
    environment:
      RUST_LOG: info
    ports:
      - "7447:7447"                # TLS only; services on other machines connect here
    volumes:
      - secrets-router:/etc/swingsafe/secrets:ro
    healthcheck:
      test: ["CMD-SHELL", "netstat -tln | grep -q ':7447 '"]
      interval: 5s
      timeout: 3s
      retries: 12
    networks: [lab]

  acquisition:
    <<: *swingsafe
    command: ["service", "acquisition", "--config", "/opt/swingsafe/deploy/lab-client.toml",
              "--set", "bus.config_file=/etc/swingsafe/secrets/zenoh-lab-client-acquisition.json5"]
    environment:
      SWINGSAFE_SERVICE_KEY_FILE: /etc/swingsafe/secrets/service-key-acquisition    # its own key only
      SWINGSAFE_STATE_DIR: /var/lib/swingsafe
    volumes:
      - secrets-acquisition:/etc/swingsafe/secrets:ro
      - state-acquisition:/var/lib/swingsafe
    healthcheck:
      test: ["CMD", "python", "-m", "services.lab.health", "acquisition",
             "--zenoh-config", "/etc/swingsafe/secrets/zenoh-lab-client-acquisition.json5"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 30s

  estimation:
    <<: *swingsafe
    command: ["service", "estimation", "--config", "/opt/swingsafe/deploy/lab-client.toml",
              "--set", "bus.config_file=/etc/swingsafe/secrets/zenoh-lab-client-estimation.json5"]
    environment:
      SWINGSAFE_SERVICE_KEY_FILE: /etc/swingsafe/secrets/service-key-estimation    # its own key only
      SWINGSAFE_STATE_DIR: /var/lib/swingsafe
    volumes:
      - secrets-estimation:/etc/swingsafe/secrets:ro
      - state-estimation:/var/lib/swingsafe
    healthcheck:
      test: ["CMD", "python", "-m", "services.lab.health", "estimation",
             "--zenoh-config", "/etc/swingsafe/secrets/zenoh-lab-client-estimation.json5"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 30s

  prediction:
    <<: *swingsafe
    command: ["service", "prediction", "--config", "/opt/swingsafe/deploy/lab-client.toml",
              "--set", "bus.config_file=/etc/swingsafe/secrets/zenoh-lab-client-prediction.json5"]
    environment:
      SWINGSAFE_SERVICE_KEY_FILE: /etc/swingsafe/secrets/service-key-prediction    # its own key only
      SWINGSAFE_STATE_DIR: /var/lib/swingsafe
    volumes:
      - secrets-prediction:/etc/swingsafe/secrets:ro
      - state-prediction:/var/lib/swingsafe
    healthcheck:
      test: ["CMD", "python", "-m", "services.lab.health", "prediction",
             "--zenoh-config", "/etc/swingsafe/secrets/zenoh-lab-client-prediction.json5"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 30s

  planning:
    <<: *swingsafe
    command: ["service", "planning", "--config", "/opt/swingsafe/deploy/lab-client.toml",
              "--set", "bus.config_file=/etc/swingsafe/secrets/zenoh-lab-client-planning.json5"]
    environment:
      SWINGSAFE_SERVICE_KEY_FILE: /etc/swingsafe/secrets/service-key-planning    # its own key only
      SWINGSAFE_STATE_DIR: /var/lib/swingsafe
    volumes:
      - secrets-planning:/etc/swingsafe/secrets:ro
      - state-planning:/var/lib/swingsafe
    healthcheck:
      test: ["CMD", "python", "-m", "services.lab.health", "planning",
             "--zenoh-config", "/etc/swingsafe/secrets/zenoh-lab-client-planning.json5"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 30s

  recorder:
    <<: *swingsafe
    # after SIGTERM the recorder drains what the bus already delivered (at most 2 s), then writes the
    # summary and index of a file that may be hours long: more than the other services' 5 s
    stop_grace_period: 20s
    command: ["service", "recorder", "--config", "/opt/swingsafe/deploy/lab-client.toml",
              "--set", "bus.config_file=/etc/swingsafe/secrets/zenoh-lab-client-recorder.json5",
              "--set", "recorder.dir=/recordings"]
    working_dir: /recordings
    environment:
      SWINGSAFE_SERVICE_KEY_FILE: /etc/swingsafe/secrets/service-key-recorder
      SWINGSAFE_STATE_DIR: /var/lib/swingsafe
    volumes:
      - secrets-recorder:/etc/swingsafe/secrets:ro
      - state-recorder:/var/lib/swingsafe
      - recordings:/recordings
    healthcheck:
      test: ["CMD", "python", "-m", "services.lab.health", "recorder",
             "--zenoh-config", "/etc/swingsafe/secrets/zenoh-lab-client-recorder.json5"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 30s

  dashboard:
    <<: *swingsafe
    command: ["service", "dashboard", "--config", "/etc/swingsafe/secrets/dashboard.toml",
              "--set", "bus.config_file=/etc/swingsafe/secrets/zenoh-lab-client-dashboard.json5"]
    environment:
      SWINGSAFE_LAB_SECRET_FILE: /etc/swingsafe/secrets/lab-secret   # it signs for every service
      SWINGSAFE_STATE_DIR: /var/lib/swingsafe       # accounts (users.json), lockout, audit.jsonl
    volumes:
      - secrets-dashboard:/etc/swingsafe/secrets:ro
      - state-dashboard:/var/lib/swingsafe
    expose:
      - "8080"                     # only the proxy reaches it
    ports:
      - "127.0.0.1:8080:8080"      # plain HTTP for this host only; the lab uses the proxy
    healthcheck:
      test: ["CMD", "python", "-m", "services.lab.health", "dashboard",
             "--zenoh-config", "/etc/swingsafe/secrets/zenoh-lab-client-dashboard.json5"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 30s

  proxy:
    image: nginx:1.27-alpine
    restart: unless-stopped
    depends_on:
      provision:
        condition: service_completed_successfully
      dashboard:
        condition: service_started
    ports:
      - "8443:8443"                # the dashboard for the lab network: TLS + basic auth
    volumes:
      - ./deploy/nginx-dashboard.conf:/etc/nginx/conf.d/default.conf:ro
      - secrets-proxy:/etc/swingsafe/secrets:ro
    healthcheck:
      # up = TLS answers and asks for the password
      test: ["CMD-SHELL", "wget -S --no-check-certificate -O /dev/null https://127.0.0.1:8443/ 2>&1 | grep -q ' 401'"]
      interval: 10s
      timeout: 5s
      retries: 3
    networks: [lab]

volumes:
  secrets: {}                      # provision only (CA key, every password, the lab secret)
  secrets-router: {}
  secrets-acquisition: {}
  secrets-estimation: {}
  secrets-prediction: {}
  secrets-planning: {}
  secrets-recorder: {}
  secrets-dashboard: {}
  secrets-proxy: {}
  state-acquisition: {}
  state-estimation: {}
  state-prediction: {}
  state-planning: {}
  state-recorder: {}
  state-dashboard: {}
  recordings: {}

networks:
  lab: {}
