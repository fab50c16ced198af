# docker compose -f docker/compose.yaml up --build
services:
  mambatalk:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      # target: prebuilt   # a binary built outside, in docker/prebuilt/ (docs/DEPLOY.md)
    image: mambatalk-server:latest
    ports:
      - "8080:8080"
    environment:
      MAMBATALK_MAX_SESSIONS: "64"
      # MAMBATALK_TOKEN: "change-me"
      # MAMBATALK_ALLOWED_ORIGINS: "https://example.com"
      # MAMBATALK_MODEL: "/models/model.safetensors"
    # volumes:
    #   - ./models:/models:ro
    stop_grace_period: 30s
    restart: unless-stopped
