# bldgctl as a Home Assistant package: Home Assistant is the thermostat gateway.
# Loads on Home Assistant 2024.10 and newer (checked on 2024.12.5 and 2025.4.4 by
# deploy/homeassistant/check_in_ha.sh; see README.md).
#
# Scope: heating only. bldgctl plans the heat pump's heating and the backup heater; this
# package never touches a climate entity that is cooling or in any mode but heat or off
# (cool, heat_cool, auto, dry, fan_only are left alone), so summer cooling stays yours.
#
# - a RESTful sensor polls /action every minute (the setpoint and mode bldgctl wants now);
# - an automation switches the climate entity to heat (climate.set_hvac_mode) and then
#   sets the temperature, or switches it off when bldgctl answers off (only from heat);
#   backup_allowed turns the backup heater's enable switch on or off;
# - a rest_command and an automation post the 5-minute telemetry in °C (°F systems are
#   converted) and raise a persistent notification when bldgctl rejects a row;
# - fail-safe (docs/gateway.md): a trigger-based template sensor keeps the last
#   fallback_schedule (also across restarts), and once valid_until plus a grace period
#   has passed without a new action an automation applies that schedule's hourly setpoint;
# - entities for the predicted indoor temperature, the next hours' plan, source, reason
#   and (with a homeowner key) this month's savings.
#
# Temperatures: bldgctl is °C on the wire. Home Assistant shows every temperature sensor
# below in the system's unit (°C or °F) and climate services take the system's unit; the
# templates convert what goes to bldgctl (telemetry) and what comes from its attributes
# (the fail-safe schedule), reading the system unit from sensor.bldgctl_setpoint.
#
# Copy to <config>/packages/bldgctl.yaml (see README.md), put the URLs and keys in
# secrets.yaml (secrets.example.yaml), and replace the entity ids below with yours:
#   climate.heat_pump              the heat pump's thermostat (its current_temperature: indoor)
#   sensor.outdoor_temperature     outdoor temperature (°C or °F: its unit is read)
#   sensor.solar_irradiance        global irradiance, W/m² (none: 0 is posted)
#   sensor.heat_pump_power         heat-pump electrical power, W (none: 0 is posted)
#   sensor.backup_heater_power     backup-heater electrical power, W (none: 0 is posted)
#   switch.backup_heater           the backup heater's enable switch (none: nothing is done)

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
        availability: "{{ value_json is defined and value_json.setpoint_c is number }}"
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
          - plan
          - fallback_schedule
  # This month's savings (GET …/savings): needs a homeowner key. Without that endpoint
  # (404) or a key, the sensor is unavailable; nothing else depends on it. The URL is a
  # template kept in secrets.yaml (this month's start to now, see secrets.example.yaml).
  - resource_template: !secret bldgctl_savings_url_template
    method: GET
    headers:
      Authorization: !secret bldgctl_homeowner_authorization
      Accept: application/json
    scan_interval: 3600
    timeout: 20
    sensor:
      - name: bldgctl savings this month
        unique_id: bldgctl_savings_month
        # A 404 body (no savings report yet) has no periods: unavailable, no error.
        value_template: >-
          {% set p = value_json.periods if value_json is mapping and value_json.periods is defined
             else [] %}{{ p[-1].savings_usd if p else '' }}
        availability: >-
          {% set p = value_json.periods if value_json is mapping and value_json.periods is defined
             else [] %}{{ p | count > 0 and p[-1].savings_usd is number }}
        unit_of_measurement: "USD"
        json_attributes:
          - periods
          - method

template:
  # Survives bldgctl being unreachable (and, as a trigger-based entity, a restart): only
  # updated while /action answers. The start trigger fills it on a fresh install.
  # `trigger:`/`condition:` (not `triggers:`/`conditions:`): the spelling that loads both
  # before and after Home Assistant 2025.5.
  - trigger:
      - platform: homeassistant
        event: start
      - platform: state
        entity_id: sensor.bldgctl_setpoint
        attribute: fallback_schedule
      - platform: state
        entity_id: sensor.bldgctl_setpoint
        attribute: valid_until
    condition:
      - condition: template
        value_template: "{{ state_attr('sensor.bldgctl_setpoint', 'fallback_schedule') is list }}"
    sensor:
      - name: bldgctl fail-safe schedule
        unique_id: bldgctl_fail_safe_schedule
        state: "{{ state_attr('sensor.bldgctl_setpoint', 'valid_until') }}"
        attributes:
          schedule: "{{ state_attr('sensor.bldgctl_setpoint', 'fallback_schedule') }}"
          unit: "{{ state_attr('sensor.bldgctl_setpoint', 'unit_of_measurement') }}"

  - sensor:
      - name: bldgctl predicted indoor temperature
        unique_id: bldgctl_predicted_indoor
        unit_of_measurement: "°C"
        device_class: temperature
        # The plan's predicted indoor temperature at the end of this hour; the attribute
        # lists the next hours (°C, as bldgctl sends them).
        state: >-
          {% set plan = state_attr('sensor.bldgctl_setpoint', 'plan') %}
          {{ plan[0].t_in_c if plan is list and plan and plan[0].t_in_c is number else none }}
        attributes:
          next_hours_c: >-
            {% set plan = state_attr('sensor.bldgctl_setpoint', 'plan') or [] %}
            {{ plan | map(attribute='t_in_c') | list }}
        availability: "{{ has_value('sensor.bldgctl_setpoint') }}"
      - name: bldgctl plan
        unique_id: bldgctl_plan
        # State: the hours planned; attribute `hours`: ts, heat pump and backup kW and the
        # predicted indoor °C of each.
        state: "{{ (state_attr('sensor.bldgctl_setpoint', 'plan') or []) | count }}"
        attributes:
          hours: "{{ state_attr('sensor.bldgctl_setpoint', 'plan') or [] }}"
        availability: "{{ has_value('sensor.bldgctl_setpoint') }}"
      - name: bldgctl source
        unique_id: bldgctl_source
        state: "{{ state_attr('sensor.bldgctl_setpoint', 'source') }}"
        availability: "{{ has_value('sensor.bldgctl_setpoint') }}"
      - name: bldgctl reason
        unique_id: bldgctl_reason
        # A state holds at most 255 characters; the attribute has the whole sentence.
        state: "{{ (state_attr('sensor.bldgctl_setpoint', 'reason') or '')[:255] }}"
        attributes:
          full: "{{ state_attr('sensor.bldgctl_setpoint', 'reason') }}"
        availability: "{{ has_value('sensor.bldgctl_setpoint') }}"

rest_command:
  bldgctl_telemetry:
    url: !secret bldgctl_telemetry_url
    method: POST
    headers:
      Authorization: !secret bldgctl_gateway_authorization
    content_type: application/json
    timeout: 15
    # One 5-minute sample in °C; bldgctl stores it idempotently per timestamp. The indoor
    # reading is in the system unit (climate entities follow it); the outdoor sensor's
    # own unit is read.
    payload: >-
      {% set sys_f = state_attr('sensor.bldgctl_setpoint', 'unit_of_measurement') == '°F'
         or state_attr('sensor.bldgctl_fail_safe_schedule', 'unit') == '°F' %}
      {% set t_in = state_attr('climate.heat_pump', 'current_temperature') | float %}
      {% set t_out = states('sensor.outdoor_temperature') | float %}
      {% set out_f = state_attr('sensor.outdoor_temperature', 'unit_of_measurement') == '°F' %}
      {{ {"samples": [{
           "ts": now().replace(second=0, microsecond=0).isoformat(),
           "t_in_c": (((t_in - 32) / 1.8) if sys_f else t_in) | round(2),
           "t_out_c": (((t_out - 32) / 1.8) if out_f else t_out) | round(2),
           "q_sol_wm2": states('sensor.solar_irradiance') | float(0),
           "p_hp_kw": states('sensor.heat_pump_power') | float(0) / 1000,
           "p_bh_kw": states('sensor.backup_heater_power') | float(0) / 1000
         }]} | to_json }}

automation:
  - id: bldgctl_apply_action
    alias: "bldgctl: apply the setpoint to the heat pump"
    description: >-
      Follow bldgctl's /action: heat at setpoint_c, or off. Heating only: a climate entity
      in any mode but heat or off (cooling) is left alone.
    mode: restart
    triggers:
      - trigger: state
        entity_id: sensor.bldgctl_setpoint
      - trigger: state
        entity_id: sensor.bldgctl_setpoint
        attribute: hvac_mode
      - trigger: state
        entity_id: sensor.bldgctl_setpoint
        attribute: backup_allowed
      - trigger: state
        entity_id: climate.heat_pump
        attribute: current_temperature
      - trigger: homeassistant
        event: start
    conditions:
      - condition: template
        value_template: "{{ states('sensor.bldgctl_setpoint') | is_number }}"
      # A stale answer (valid_until plus the fail-safe's grace period has passed) is the
      # fail-safe's to handle: the two never apply different setpoints in turn.
      - condition: template
        value_template: >-
          {% set until = state_attr('sensor.bldgctl_setpoint', 'valid_until') | as_datetime %}
          {{ until is none or now() < until + timedelta(seconds=300) }}
    actions:
      - if:
          - condition: template
            value_template: "{{ has_value('switch.backup_heater') }}"
        then:
          - action: >-
              switch.turn_{{ 'on' if state_attr('sensor.bldgctl_setpoint', 'backup_allowed')
              else 'off' }}
            target:
              entity_id: switch.backup_heater
      - condition: template
        value_template: "{{ states('climate.heat_pump') in ['heat', 'off'] }}"
      - choose:
          - conditions:
              - condition: template
                value_template: "{{ state_attr('sensor.bldgctl_setpoint', 'hvac_mode') == 'off' }}"
            sequence:
              - condition: template
                value_template: "{{ states('climate.heat_pump') == 'heat' }}"
              - action: climate.set_hvac_mode
                target:
                  entity_id: climate.heat_pump
                data:
                  hvac_mode: "off"
        default:
          # set_hvac_mode first: integrations such as generic_thermostat ignore an
          # hvac_mode inside set_temperature, so an off thermostat would stay off. An off
          # one is switched to heat only while the room is below the setpoint, so a
          # summer answer (the comfort schedule in thermostat mode) turns nothing on.
          - if:
              - condition: template
                value_template: >-
                  {% set t = state_attr('climate.heat_pump', 'current_temperature') %}
                  {{ states('climate.heat_pump') != 'heat' and (t is not number
                     or t < states('sensor.bldgctl_setpoint') | float) }}
            then:
              - action: climate.set_hvac_mode
                target:
                  entity_id: climate.heat_pump
                data:
                  hvac_mode: heat
          - action: climate.set_temperature
            target:
              entity_id: climate.heat_pump
            data:
              # The sensor's state is in the system unit already (°F systems: converted).
              temperature: "{{ states('sensor.bldgctl_setpoint') | float | round(1) }}"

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
        response_variable: posted
        continue_on_error: true
      # Rejected rows come back in a 200 body: say so instead of losing them.
      - if:
          - condition: template
            value_template: >-
              {{ posted is not defined or posted.status != 200
                 or (posted.content.rejected | default(0)) > 0 }}
        then:
          - action: persistent_notification.create
            data:
              notification_id: bldgctl_telemetry
              title: "bldgctl rejected telemetry"
              message: >-
                {% if posted is not defined %}bldgctl did not answer.
                {% elif posted.status != 200 %}HTTP {{ posted.status }}: {{ posted.content }}
                {% else %}{% for r in posted.content.rejections %}{{ r.field }}: {{ r.reason }}
                {% endfor %}{% endif %}

  - id: bldgctl_fail_safe
    alias: "bldgctl: fail-safe schedule after valid_until"
    description: >-
      No fresh action for valid_until plus a grace period: apply the hour's setpoint of the
      last fallback_schedule (heating only, as above).
    mode: single
    variables:
      # A healthy daemon's next answer comes within a minute of valid_until. The apply
      # automation's condition uses the same 300 s.
      grace_s: 300
    triggers:
      - trigger: time_pattern
        minutes: "/1"
    conditions:
      - condition: template
        value_template: >-
          {% set until = states('sensor.bldgctl_fail_safe_schedule') | as_datetime %}
          {{ until is not none and now() >= until + timedelta(seconds=grace_s) }}
    actions:
      - variables:
          step: >-
            {% set ns = namespace(step=none) %}
            {% for s in state_attr('sensor.bldgctl_fail_safe_schedule', 'schedule') or [] %}
              {% if (s.ts | as_datetime) <= now() %}{% set ns.step = s %}{% endif %}
            {% endfor %}
            {{ ns.step }}
          sys_f: "{{ state_attr('sensor.bldgctl_fail_safe_schedule', 'unit') == '°F' }}"
      - condition: template
        value_template: "{{ step is mapping }}"
      - if:
          - condition: template
            value_template: "{{ has_value('switch.backup_heater') }}"
        then:
          - action: "switch.turn_{{ 'on' if step.backup_allowed else 'off' }}"
            target:
              entity_id: switch.backup_heater
      - condition: template
        value_template: "{{ states('climate.heat_pump') in ['heat', 'off'] }}"
      - if:
          - condition: template
            value_template: "{{ states('climate.heat_pump') != 'heat' }}"
        then:
          - action: climate.set_hvac_mode
            target:
              entity_id: climate.heat_pump
            data:
              hvac_mode: heat
      - action: climate.set_temperature
        target:
          entity_id: climate.heat_pump
        data:
          temperature: >-
            {% set c = step.setpoint_c | float %}
            {{ ((c * 1.8 + 32) if sys_f else c) | round(1) }}
