# Redocly CLI configuration for scripts/openapi-lint, which lints openapi/openapi.json (the
# document `isac-uav openapi` prints and `GET /openapi.json` serves) and must stay clean.
#
# `recommended-strict` is Redocly's `recommended` ruleset with every warning raised to an error,
# so a warning fails CI as well. No rule is turned off.
#
# Four rules have exceptions at named locations only, listed with their reasons in
# .redocly.lint-ignore.yaml beside this file (Redocly reads it from the config's directory), so
# each rule still applies to every other path, operation and schema:
#   - operation-4xx-response: the 9 open routes outside /v1 (/, /ui, /ui/, /docs, /docs/,
#     /favicon.ico, /healthz, /readyz, /openapi.json) take no parameters and no body, so no
#     client error is theirs to answer (an unknown path or method is the router's 404/405).
#   - operation-2xx-response: /docs (303 to /docs/) and /ui (308 to /ui/) only redirect.
#   - no-path-trailing-slash: /docs/ and /ui/ are the pages' real addresses (Swagger UI and the
#     dashboard load their files relative to them); the slash-less forms are the redirects above.
#   - no-unused-components: JobEventData, the parsed `data` of an event-stream event, is named for
#     clients whose SSE helper yields parsed data (the event stream's description and its
#     `x-event-data` point to it); the response schema itself is JobEvent, the event before
#     parsing, which schemathesis checks the stream against.
extends:
  - recommended-strict
