# Exceptions to redocly.yaml's `recommended-strict` rules, one location each; the reasons are in
# redocly.yaml. Regenerating this file (`redocly lint --generate-ignore-file`) drops these
# comments: add an entry by hand, with its reason in redocly.yaml.
../../openapi/openapi.json:
  operation-4xx-response:
    - '#/paths/~1/get/responses'
    - '#/paths/~1docs/get/responses'
    - '#/paths/~1docs~1/get/responses'
    - '#/paths/~1favicon.ico/get/responses'
    - '#/paths/~1healthz/get/responses'
    - '#/paths/~1openapi.json/get/responses'
    - '#/paths/~1readyz/get/responses'
    - '#/paths/~1ui/get/responses'
    - '#/paths/~1ui~1/get/responses'
  operation-2xx-response:
    - '#/paths/~1docs/get/responses'
    - '#/paths/~1ui/get/responses'
  no-path-trailing-slash:
    - '#/paths/~1docs~1'
    - '#/paths/~1ui~1'
  no-unused-components:
    - '#/components/schemas/JobEventData'
