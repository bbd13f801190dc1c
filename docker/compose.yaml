# A server and two viewers: `docker compose -f docker/compose.yaml up` from the repository root.
services:
  server:
    build: {context: .., dockerfile: docker/Dockerfile.server}
    command: ["serve", "--host", "0.0.0.0", "--port", "8765", "--ops-host", "0.0.0.0", "--ops-port", "9108",
              "--checkpoint", "/var/lib/flatcloud", "--log-format", "json"]
    ports: ["8765:8765", "9108:9108"]
    volumes: ["checkpoints:/var/lib/flatcloud"]
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:9108/healthz', timeout=2)"]
      interval: 5s
      retries: 12
  viewer-a:
    build: {context: .., dockerfile: docker/Dockerfile.viewer}
    command: ["watch", "ws://server:8765", "--name", "viewer-a", "--quiet"]
    depends_on: {server: {condition: service_healthy}}
  viewer-b:
    build: {context: .., dockerfile: docker/Dockerfile.viewer}
    command: ["render", "ws://server:8765", "--frames", "100", "--camera", "orbit:135,35,0.8", "--out", "/out/viewer-b.png"]
    volumes: ["./out:/out"]
    depends_on: {server: {condition: service_healthy}}
volumes:
  checkpoints: {}
