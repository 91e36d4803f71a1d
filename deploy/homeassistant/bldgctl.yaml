# bldgctl as a Home Assistant package: Home Assistant is the thermostat gateway.
#
# - a RESTful sensor polls /action every minute (the setpoint and mode bldgctl wants now);
# - an automation applies setpoint_c and hvac_mode to the heat pump's climate entity;
# - a rest_command and an automation post the 5-minute telemetry to bldgctl;
# - fail-safe (docs/gateway.md): a trigger-based template sensor keeps the last
#   fallback_schedule, and once valid_until has passed without a new action (bldgctl, the
#   network or its database down) an automation applies that schedule's hourly setpoint.
#
# Copy to <config>/packages/bldgctl.yaml (see README.md), put the URLs and the gateway key
# in secrets.yaml (secrets.example.yaml), and replace the entity ids below with yours:
#   climate.heat_pump              the heat pump's thermostat (current_temperature: indoor °C)
#   sensor.outdoor_temperature     outdoor temperature, °C
#   sensor.solar_irradiance        global irradiance, W/m² (none: 0 is posted)
#   sensor.heat_pump_power         heat-pump electrical power, W
#   sensor.backup_heater_power     backup-heater electrical power, W (none: 0 is posted)

rest:
  - resource: !secret bldgctl_action_url
    method: GET
    headers:
      Authorization: !secret bldgctl_gateway_authorization
      Accept: application/json
    scan_interval: 60
    timeout: 10
    sensor:
      - name: bldgctl setpoint
        unique_id: bldgctl_setpoint
        value_template: "{{ value_json.setpoint_c }}"
        unit_of_measurement: "°C"
        device_class: temperature
        json_attributes:
          - hvac_mode
          - source
          - reason
          - p_hp_kw
          - p_bh_kw
          - backup_allowed
          - valid_from
          - valid_until
          - generated_at
          - fallback_schedule

template:
  # Survives bldgctl being unreachable: only updated while /action answers.
  - triggers:
      - trigger: state
        entity_id: sensor.bldgctl_setpoint
        attribute: fallback_schedule
    conditions:
      - condition: template
        value_template: "{{ state_attr('sensor.bldgctl_setpoint', 'fallback_schedule') is list }}"
    sensor:
      - name: bldgctl fail-safe schedule
        unique_id: bldgctl_fail_safe_schedule
        state: "{{ state_attr('sensor.bldgctl_setpoint', 'valid_until') }}"
        attributes:
          schedule: "{{ state_attr('sensor.bldgctl_setpoint', 'fallback_schedule') }}"

rest_command:
  bldgctl_telemetry:
    url: !secret bldgctl_telemetry_url
    method: POST
    headers:
      Authorization: !secret bldgctl_gateway_authorization
    content_type: application/json
    timeout: 15
    # One 5-minute sample; bldgctl stores it idempotently per timestamp.
    payload: >-
      {{ {"samples": [{
           "ts": now().replace(second=0, microsecond=0).isoformat(),
           "t_in_c": state_attr('climate.heat_pump', 'current_temperature') | float,
           "t_out_c": states('sensor.outdoor_temperature') | float,
           "q_sol_wm2": states('sensor.solar_irradiance') | float(0),
           "p_hp_kw": states('sensor.heat_pump_power') | float(0) / 1000,
           "p_bh_kw": states('sensor.backup_heater_power') | float(0) / 1000
         }]} | to_json }}

automation:
  - id: bldgctl_apply_action
    alias: "bldgctl: apply the setpoint to the heat pump"
    description: "Follow bldgctl's /action: setpoint_c and hvac_mode (heat or off)."
    mode: restart
    triggers:
      - trigger: state
        entity_id: sensor.bldgctl_setpoint
      - trigger: state
        entity_id: sensor.bldgctl_setpoint
        attribute: hvac_mode
      - trigger: homeassistant
        event: start
    conditions:
      - condition: template
        value_template: "{{ states('sensor.bldgctl_setpoint') | is_number }}"
    actions:
      - choose:
          - conditions:
              - condition: template
                value_template: "{{ state_attr('sensor.bldgctl_setpoint', 'hvac_mode') == 'off' }}"
            sequence:
              - action: climate.set_hvac_mode
                target:
                  entity_id: climate.heat_pump
                data:
                  hvac_mode: "off"
        default:
          - action: climate.set_temperature
            target:
              entity_id: climate.heat_pump
            data:
              hvac_mode: heat
              temperature: "{{ states('sensor.bldgctl_setpoint') | float }}"

  - id: bldgctl_post_telemetry
    alias: "bldgctl: post telemetry every 5 minutes"
    mode: single
    triggers:
      - trigger: time_pattern
        minutes: "/5"
    conditions:
      # Post only real readings: bldgctl never fills a gap, so skipping is better than a guess.
      - condition: template
        value_template: >-
          {{ state_attr('climate.heat_pump', 'current_temperature') is number
             and states('sensor.outdoor_temperature') | is_number }}
    actions:
      - action: rest_command.bldgctl_telemetry

  - id: bldgctl_fail_safe
    alias: "bldgctl: fail-safe schedule after valid_until"
    description: "No fresh action: apply the hour's setpoint of the last fallback_schedule."
    mode: single
    triggers:
      - trigger: time_pattern
        minutes: "/5"
    conditions:
      - condition: template
        value_template: >-
          {% set until = states('sensor.bldgctl_fail_safe_schedule') | as_datetime %}
          {{ until is not none and now() >= until }}
    actions:
      - variables:
          step: >-
            {% set ns = namespace(step=none) %}
            {% for s in state_attr('sensor.bldgctl_fail_safe_schedule', 'schedule') or [] %}
              {% if (s.ts | as_datetime) <= now() %}{% set ns.step = s %}{% endif %}
            {% endfor %}
            {{ ns.step }}
      - condition: template
        value_template: "{{ step is mapping }}"
      - action: climate.set_temperature
        target:
          entity_id: climate.heat_pump
        data:
          hvac_mode: heat
          temperature: "{{ step.setpoint_c | float }}"
