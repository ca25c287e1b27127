<?xml version="1.0" encoding="UTF-8"?>
<!-- Written by hand, as another tool (Simulink, Dymola, a vendor's code generator) exports a
     controller FMU: FMI 2.0 co-simulation, the maglev controller contract variable by variable
     (docs/own_controller.md, "A controller FMU from another tool"). Indices in
     ModelStructure count the ScalarVariables from 1: kp 1, kd 2, ka 3, Tf 4, acc[1..8] 5..12,
     gap[1..8] 13..20, voltage[1..8] 21..28. -->
<fmiModelDescription
  fmiVersion="2.0"
  modelName="VendorPdController"
  guid="{6f1c3a52-9d0e-4b7a-8f21-3c5e7d9a0b14}"
  description="PD + acceleration levitation controller, 8 channels, plain C (a test FMU of maglev-cosim)"
  generationTool="hand-written"
  variableNamingConvention="structured"
  numberOfEventIndicators="0">
  <CoSimulation
    modelIdentifier="VendorPdController"
    canHandleVariableCommunicationStepSize="true"
    canGetAndSetFMUstate="true"
    canNotUseMemoryManagementFunctions="true"/>
  <UnitDefinitions>
    <Unit name="m"><BaseUnit m="1"/></Unit>
    <Unit name="m/s2"><BaseUnit m="1" s="-2"/></Unit>
    <Unit name="s"><BaseUnit s="1"/></Unit>
    <Unit name="V"><BaseUnit kg="1" m="2" s="-3" A="-1"/></Unit>
    <Unit name="V/m"><BaseUnit kg="1" m="1" s="-3" A="-1"/></Unit>
    <Unit name="V.s/m"><BaseUnit kg="1" m="1" s="-2" A="-1"/></Unit>
    <Unit name="V.s2/m"><BaseUnit kg="1" m="1" s="-1" A="-1"/></Unit>
  </UnitDefinitions>
  <DefaultExperiment startTime="0.0" stepSize="0.001"/>
  <ModelVariables>
    <!-- 1 --><ScalarVariable name="kp" valueReference="0" causality="parameter" variability="fixed" initial="exact" description="gain on the gap deviation">
      <Real unit="V/m" start="20000.0"/></ScalarVariable>
    <!-- 2 --><ScalarVariable name="kd" valueReference="1" causality="parameter" variability="fixed" initial="exact" description="gain on the filtered gap rate">
      <Real unit="V.s/m" start="1000.0"/></ScalarVariable>
    <!-- 3 --><ScalarVariable name="ka" valueReference="2" causality="parameter" variability="fixed" initial="exact" description="gain on the sensor acceleration">
      <Real unit="V.s2/m" start="10.0"/></ScalarVariable>
    <!-- 4 --><ScalarVariable name="Tf" valueReference="3" causality="parameter" variability="fixed" initial="exact" description="time constant of the gap differentiator's filter (> 0)">
      <Real unit="s" start="0.002"/></ScalarVariable>
    <!-- 5 --><ScalarVariable name="acc[1]" valueReference="10" causality="input" variability="continuous" description="absolute acceleration of sensor 1, down +">
      <Real unit="m/s2" start="0.0"/></ScalarVariable>
    <!-- 6 --><ScalarVariable name="acc[2]" valueReference="11" causality="input" variability="continuous" description="absolute acceleration of sensor 2, down +">
      <Real unit="m/s2" start="0.0"/></ScalarVariable>
    <!-- 7 --><ScalarVariable name="acc[3]" valueReference="12" causality="input" variability="continuous" description="absolute acceleration of sensor 3, down +">
      <Real unit="m/s2" start="0.0"/></ScalarVariable>
    <!-- 8 --><ScalarVariable name="acc[4]" valueReference="13" causality="input" variability="continuous" description="absolute acceleration of sensor 4, down +">
      <Real unit="m/s2" start="0.0"/></ScalarVariable>
    <!-- 9 --><ScalarVariable name="acc[5]" valueReference="14" causality="input" variability="continuous" description="absolute acceleration of sensor 5, down +">
      <Real unit="m/s2" start="0.0"/></ScalarVariable>
    <!-- 10 --><ScalarVariable name="acc[6]" valueReference="15" causality="input" variability="continuous" description="absolute acceleration of sensor 6, down +">
      <Real unit="m/s2" start="0.0"/></ScalarVariable>
    <!-- 11 --><ScalarVariable name="acc[7]" valueReference="16" causality="input" variability="continuous" description="absolute acceleration of sensor 7, down +">
      <Real unit="m/s2" start="0.0"/></ScalarVariable>
    <!-- 12 --><ScalarVariable name="acc[8]" valueReference="17" causality="input" variability="continuous" description="absolute acceleration of sensor 8, down +">
      <Real unit="m/s2" start="0.0"/></ScalarVariable>
    <!-- 13 --><ScalarVariable name="gap[1]" valueReference="20" causality="input" variability="continuous" description="air-gap deviation at sensor 1 from z0, + = larger gap">
      <Real unit="m" start="0.0"/></ScalarVariable>
    <!-- 14 --><ScalarVariable name="gap[2]" valueReference="21" causality="input" variability="continuous" description="air-gap deviation at sensor 2 from z0, + = larger gap">
      <Real unit="m" start="0.0"/></ScalarVariable>
    <!-- 15 --><ScalarVariable name="gap[3]" valueReference="22" causality="input" variability="continuous" description="air-gap deviation at sensor 3 from z0, + = larger gap">
      <Real unit="m" start="0.0"/></ScalarVariable>
    <!-- 16 --><ScalarVariable name="gap[4]" valueReference="23" causality="input" variability="continuous" description="air-gap deviation at sensor 4 from z0, + = larger gap">
      <Real unit="m" start="0.0"/></ScalarVariable>
    <!-- 17 --><ScalarVariable name="gap[5]" valueReference="24" causality="input" variability="continuous" description="air-gap deviation at sensor 5 from z0, + = larger gap">
      <Real unit="m" start="0.0"/></ScalarVariable>
    <!-- 18 --><ScalarVariable name="gap[6]" valueReference="25" causality="input" variability="continuous" description="air-gap deviation at sensor 6 from z0, + = larger gap">
      <Real unit="m" start="0.0"/></ScalarVariable>
    <!-- 19 --><ScalarVariable name="gap[7]" valueReference="26" causality="input" variability="continuous" description="air-gap deviation at sensor 7 from z0, + = larger gap">
      <Real unit="m" start="0.0"/></ScalarVariable>
    <!-- 20 --><ScalarVariable name="gap[8]" valueReference="27" causality="input" variability="continuous" description="air-gap deviation at sensor 8 from z0, + = larger gap">
      <Real unit="m" start="0.0"/></ScalarVariable>
    <!-- 21 --><ScalarVariable name="voltage[1]" valueReference="30" causality="output" variability="continuous" initial="calculated" description="voltage deviation of circuit 1">
      <Real unit="V"/></ScalarVariable>
    <!-- 22 --><ScalarVariable name="voltage[2]" valueReference="31" causality="output" variability="continuous" initial="calculated" description="voltage deviation of circuit 2">
      <Real unit="V"/></ScalarVariable>
    <!-- 23 --><ScalarVariable name="voltage[3]" valueReference="32" causality="output" variability="continuous" initial="calculated" description="voltage deviation of circuit 3">
      <Real unit="V"/></ScalarVariable>
    <!-- 24 --><ScalarVariable name="voltage[4]" valueReference="33" causality="output" variability="continuous" initial="calculated" description="voltage deviation of circuit 4">
      <Real unit="V"/></ScalarVariable>
    <!-- 25 --><ScalarVariable name="voltage[5]" valueReference="34" causality="output" variability="continuous" initial="calculated" description="voltage deviation of circuit 5">
      <Real unit="V"/></ScalarVariable>
    <!-- 26 --><ScalarVariable name="voltage[6]" valueReference="35" causality="output" variability="continuous" initial="calculated" description="voltage deviation of circuit 6">
      <Real unit="V"/></ScalarVariable>
    <!-- 27 --><ScalarVariable name="voltage[7]" valueReference="36" causality="output" variability="continuous" initial="calculated" description="voltage deviation of circuit 7">
      <Real unit="V"/></ScalarVariable>
    <!-- 28 --><ScalarVariable name="voltage[8]" valueReference="37" causality="output" variability="continuous" initial="calculated" description="voltage deviation of circuit 8">
      <Real unit="V"/></ScalarVariable>
  </ModelVariables>
  <ModelStructure>
    <Outputs>
      <Unknown index="21" dependencies="5 13" dependenciesKind="fixed fixed"/>
      <Unknown index="22" dependencies="6 14" dependenciesKind="fixed fixed"/>
      <Unknown index="23" dependencies="7 15" dependenciesKind="fixed fixed"/>
      <Unknown index="24" dependencies="8 16" dependenciesKind="fixed fixed"/>
      <Unknown index="25" dependencies="9 17" dependenciesKind="fixed fixed"/>
      <Unknown index="26" dependencies="10 18" dependenciesKind="fixed fixed"/>
      <Unknown index="27" dependencies="11 19" dependenciesKind="fixed fixed"/>
      <Unknown index="28" dependencies="12 20" dependenciesKind="fixed fixed"/>
    </Outputs>
    <InitialUnknowns>
      <Unknown index="21"/>
      <Unknown index="22"/>
      <Unknown index="23"/>
      <Unknown index="24"/>
      <Unknown index="25"/>
      <Unknown index="26"/>
      <Unknown index="27"/>
      <Unknown index="28"/>
    </InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
