# Entries for Home Assistant's secrets.yaml (never commit the real file).
# With one building the short paths serve it (/action, /telemetry); with several, use
# /v1/buildings/<building id>/action and /v1/buildings/<building id>/telemetry.
bldgctl_action_url: "http://bldgctl.local:8080/v1/buildings/house-1/action"
bldgctl_telemetry_url: "http://bldgctl.local:8080/v1/buildings/house-1/telemetry"
# A gateway key of that building (bldgctl keys create --role gateway --building house-1),
# with the "Bearer " prefix: Home Assistant substitutes whole values only.
bldgctl_gateway_authorization: "Bearer bldg_<key id>_<secret>"
