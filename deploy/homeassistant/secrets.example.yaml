# Entries for Home Assistant's secrets.yaml (never commit the real file).
# With one building the short paths serve it (/action, /telemetry); with several, use
# /v1/buildings/<building id>/action and /v1/buildings/<building id>/telemetry.
# Use https:// (a TLS reverse proxy in front of bldgctl): the keys travel in the headers.
bldgctl_action_url: "https://bldgctl.example.net/v1/buildings/house-1/action"
bldgctl_telemetry_url: "https://bldgctl.example.net/v1/buildings/house-1/telemetry"
# A gateway key of that building (bldgctl keys create --role gateway --building house-1),
# with the "Bearer " prefix: Home Assistant substitutes whole values only.
bldgctl_gateway_authorization: "Bearer bldg_<key id>_<secret>"
# A homeowner key of that building, for the savings sensor only (…/savings is not open to
# gateway keys): bldgctl keys create --role homeowner --building house-1
bldgctl_homeowner_authorization: "Bearer bldg_<key id>_<secret>"
# This month's savings, from the month's start to now (a template: Home Assistant fills
# in the dates at each poll). Replace the address and the building id.
bldgctl_savings_url_template: >-
  https://bldgctl.example.net/v1/buildings/house-1/savings?period=month&from={{
  now().replace(day=1, hour=0, minute=0, second=0, microsecond=0).isoformat() | urlencode
  }}&to={{ now().replace(microsecond=0).isoformat() | urlencode }}
